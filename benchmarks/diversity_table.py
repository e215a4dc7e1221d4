"""The fidelity / off-support disagreement frontier from ``benchmarks/diversity.py`` result files.

One row per result file and regulariser setting: the worst per-elite, per-dimension in-support MSE ratio against the
frozen pre-trained elites (and its dimension; ``obs_dim`` is the reward), and the standardised disagreement as a
ratio to the frozen models' on each off-support dataset and in support; a last column says whether the row meets
both targets (every elite-dimension within +25%, and x2 on every off-support set)::

    python benchmarks/diversity_table.py benchmarks/results/diversity_*-d4rl-*.json
"""

from __future__ import annotations

import argparse
import json
import os


def setting(args: dict, method: str) -> str:
    """The regulariser settings a result file's row ran with, beyond the defaults."""
    if method.startswith("disagreement"):
        parts = [f"off-support disagreement, ratio {args.get('variance_ratio', 4.0):g}"]
        if args.get("state_noise"):
            parts.append(f"state noise {args['state_noise']:g}")
        return ", ".join(parts)
    parts = [f"scoring {args.get('scoring', 'epistemic')}"]
    own = 0.1 if args.get("scoring") == "whitened" else 1.0  # the scoring's own default (MutualInformationRegularizer)
    temperature = own if args.get("temperature") is None else args["temperature"]
    if temperature != 1.0:
        parts.append(f"T {temperature:g}")
    actions = args.get("action_source", args.get("mi_actions", "policy"))  # mi_actions: the name on an earlier branch
    if actions != "policy":
        parts.append(f"{actions} actions")
    if args.get("diversity_starts", "data") != "data":
        parts.append(f"{args['diversity_starts']} starts")
    return ", ".join(parts)


def rows(paths: list[str]) -> list[str]:
    lines = [
        "| env | seed | regulariser setting | fidelity_coef | worst fidelity ratio (dim) | random-policy data "
        "| medium-replay data | in support | both targets |",
        "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for path in paths:
        with open(path) as file:
            result = json.load(file)
        args = result["args"]
        coefs = iter(args.get("fidelity_coefs") or [1.0])
        for row in result["rows"]:
            if not row["method"].startswith(("mi", "disagreement")):
                continue
            label = row["method"]
            coef = label.split("fidelity ")[1].rstrip(")") if "fidelity " in label else f"{next(coefs):g}"
            off = {k: v for k, v in row.items() if k.startswith("std_disagreement_ratio[") and "support" not in k}
            random = next((v for k, v in off.items() if "random" in k), float("nan"))
            replay = next((v for k, v in off.items() if "replay" in k), float("nan"))
            met = row["fidelity_worst_ratio"] <= 1.25 and min(off.values(), default=0.0) >= 2.0
            lines.append(
                f"| {args['env']} | {args['seed']} | {setting(args, label)} | {coef} | {row['fidelity_worst_ratio']:.2f} "
                f"({row['fidelity_worst_dim']}) | {random:.2f} | {replay:.2f} | "
                f"{row['std_disagreement_ratio[in support]']:.2f} | {'yes' if met else 'no'} |"
            )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("paths", nargs="+", help="diversity result JSONs")
    args = parser.parse_args()
    missing = [path for path in args.paths if not os.path.exists(path)]
    if missing:
        raise SystemExit(f"No such result file: {missing}")
    print("\n".join(rows(args.paths)))


if __name__ == "__main__":
    main()
