"""The learning criteria of a set of suite jobs, from their result files: reaching and holding the behaviour data's level.

Reads the job JSONs (``<results>/jobs/*.json`` of a suite folder, or a folder of copied job JSONs such as
``benchmarks/results/learning/d4rl-real-ratio/``) and writes a markdown report: per dataset, sweep point and method,
the step at which each seed first reached the data's normalised return, whether its last 3 evaluations all stayed at
80% of it or above, and their mean over the seeds; MoDAP against MAPLE-mode by that mean; the evaluation episodes
that fell below half the data's level once a seed had reached it; with ``--late-from``, each seed's mean and median
episode from that step on; each seed's curve every
``--every`` steps. Only finished jobs count (a job still running toward a longer ``--steps`` is left out;
``--min-steps`` keeps the jobs trained at least that far, so that seeds of different lengths are not averaged)::

    python benchmarks/learning_report.py benchmarks/results/learning/d4rl-real-ratio --point real_ratio=0.5 \\
        --output benchmarks/results/learning/d4rl-real-ratio/REPORT.md

The data's levels come from the datasets on this machine (``dataset_scores``), or from ``--data-level id=score``.
``--into docs/results.md BLOCK`` regenerates the report where ``docs/results.md`` keeps it, between the lines
``<!-- BLOCK -->`` and ``<!-- /BLOCK -->``.
"""

from __future__ import annotations

import argparse
import glob
import os
from collections import defaultdict

from sb3_modap.benchmark.job import read_json
from sb3_modap.benchmark.report import (
    data_level_rows,
    data_level_table,
    dataset_scores,
    episodes_below_level,
    late_scores,
    with_trained_actor_results,
)
from sb3_modap.benchmark.spec import method_label
from sb3_modap.common.save_util import atomic_path


def load_results(folders: list[str], point: str | None, min_steps: int = 0) -> list[dict]:
    results = {}
    for folder in folders:
        pattern = (
            os.path.join(folder, "jobs", "*.json")
            if os.path.isdir(os.path.join(folder, "jobs"))
            else os.path.join(folder, "*.json")
        )
        for path in sorted(glob.glob(pattern)):
            result = read_json(path)
            if not result or result.get("status") != "done" or "curve" not in result or result["steps"] < min_steps:
                continue
            label = ",".join(f"{key}={value}" for key, value in (result.get("point") or {}).items())
            if point is None or label == point:
                results[result["job_id"]] = result  # a job copied into several folders counts once
    return with_trained_actor_results(list(results.values()))


def fall_table(results: list[dict], data_scores: dict[str, float]) -> list[str]:
    rows = episodes_below_level(results, data_scores)
    if not rows:
        return []
    lines = [
        "",
        "Evaluation episodes below half of the data's level, from each seed's first evaluation at the level on:",
        "",
        "| dataset | sweep point | method | episodes below half | of |",
        "| --- | --- | --- | ---: | ---: |",
    ]
    for row in rows:
        lines.append(
            f"| `{row['dataset']}` | {row['point']} | {method_label(row['method'])} | {row['below']} | {row['episodes']} |"
        )
    return lines


def late_table(results: list[dict], from_step: int) -> list[str]:
    rows = late_scores(results, from_step)
    if not rows:
        return []
    lines = [
        "",
        f"Each seed from {from_step:,} updates on: the mean of its evaluations and the median of their episodes (a gap in "
        "the medians is a gap in the typical episode, not a few failed ones):",
        "",
        "| dataset | sweep point | method | seed | evaluations | mean | median episode |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: |",
    ]
    for row in rows:
        median = "" if row["median_episode"] is None else f"{row['median_episode']:.1f}"
        lines.append(
            f"| `{row['dataset']}` | {row['point']} | {method_label(row['method'])} | {row['seed']} | {row['evaluations']} "
            f"| {row['mean']:.1f} | {median} |"
        )
    return lines


def report(results: list[dict], data_scores: dict[str, float], every: int, late_from: int | None = None) -> str:
    rows = data_level_rows(results, data_scores)
    lines = data_level_table(results, data_scores)[1:]  # the table.md block, without its leading blank line
    unlevelled = sorted({r["dataset"] for r in results} - set(data_scores))
    if unlevelled:
        lines += [
            "",
            f"No data level for {', '.join(f'`{d}`' for d in unlevelled)} (not on this machine, or without reference"
            " scores): those jobs are only in the curves below; `--data-level ID=SCORE` gives a level.",
        ]
    last_means: dict[tuple[str, str], dict[str, float]] = defaultdict(dict)  # by (dataset, point): one comparison each
    for row in rows:
        last_means[(row["dataset"], row["point"])][row["method"]] = row["last_mean"]
    pairs = {key: means for key, means in last_means.items() if {"mi", "maple"} <= set(means)}
    if pairs:
        ahead = sum(means["mi"] >= means["maple"] for means in pairs.values())
        several_points = len({point for _, point in pairs}) > 1
        lines += [
            "",
            f"MoDAP against MAPLE-mode by the last-3 mean: ahead or level on {ahead} of {len(pairs)} datasets ("
            + "; ".join(
                f"`{dataset}`{f' ({point})' if several_points else ''} {m['mi']:.1f} against {m['maple']:.1f}"
                for (dataset, point), m in pairs.items()
            )
            + ").",
        ]
    lines += fall_table(results, data_scores)
    if late_from is not None:
        lines += late_table(results, late_from)
    lines += ["", f"Each seed's normalised score every {every:,} updates:", ""]
    for dataset in sorted({r["dataset"] for r in results}):
        group = sorted((r for r in results if r["dataset"] == dataset), key=lambda r: (r["method"], r.get("seed", 0)))
        steps = sorted({p["step"] for r in group for p in r["curve"] if p["step"] % every == 0})
        lines += [f"`{dataset}`:", "", f"| method | seed | {' | '.join(f'{s / 1000:g}k' for s in steps)} |",
                  f"| --- | ---: |{' ---: |' * len(steps)}"]  # fmt: skip
        for result in group:
            scores = {p["step"]: p.get("normalized_score") for p in result["curve"]}
            cells = ["" if scores.get(s) is None else f"{scores[s]:.1f}" for s in steps]
            lines.append(f"| {method_label(result['method'])} | {result.get('seed')} | {' | '.join(cells)} |")
        lines.append("")
    return "\n".join(lines)


def replace_block(document: str, block: str, text: str) -> str:
    """``document`` with what lies between its lines ``<!-- block -->`` and ``<!-- /block -->`` replaced by ``text``.

    :raises ValueError: when the two marker lines are not there exactly once each, in that order.
    """
    start, end = f"<!-- {block} -->", f"<!-- /{block} -->"
    lines = document.split("\n")
    starts = [i for i, line in enumerate(lines) if line.strip() == start]
    ends = [i for i, line in enumerate(lines) if line.strip() == end]
    if len(starts) != 1 or len(ends) != 1 or starts[0] > ends[0]:
        raise ValueError(
            f"The document needs the line {start!r} once and, after it, the line {end!r} once"
            f" (found {len(starts)} and {len(ends)}): add them around the report's place."
        )
    return "\n".join([*lines[: starts[0] + 1], text.rstrip("\n"), *lines[ends[0] :]])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folders", nargs="+", help="suite results folders or folders of job JSONs")
    parser.add_argument("--point", help="only the jobs of this sweep point, e.g. real_ratio=0.5")
    parser.add_argument("--data-level", nargs="*", default=[], metavar="ID=SCORE", help="the data's level of a dataset")
    parser.add_argument("--min-steps", type=int, default=0, help="only the jobs trained this far (a curve's length)")
    parser.add_argument("--every", type=int, default=5000, help="curve columns every this many updates")
    parser.add_argument("--late-from", type=int, help="also each seed's mean and median episode from this step on")
    parser.add_argument("--output", help="also write the report here")
    parser.add_argument(
        "--into", nargs=2, metavar=("FILE", "BLOCK"),
        help="also put the report between the lines <!-- BLOCK --> and <!-- /BLOCK --> of FILE (e.g. docs/results.md)",
    )  # fmt: skip
    args = parser.parse_args()
    results = load_results(args.folders, args.point, args.min_steps)
    if not results:
        raise SystemExit(f"No finished job results in {args.folders} (point {args.point!r}).")
    scores = dataset_scores([r["dataset"] for r in results])
    for item in args.data_level:
        dataset_id, _, score = item.rpartition("=")
        if not dataset_id:
            raise SystemExit(f"--data-level takes ID=SCORE, got {item!r}")
        scores[dataset_id] = float(score)
    text = report(results, scores, args.every, args.late_from)
    print(text)
    if args.output:
        with atomic_path(args.output, "the learning report") as tmp:
            tmp.write_text(text + "\n")
    if args.into:
        document, block = args.into
        with open(document, encoding="utf-8") as file:
            original = file.read()
        try:
            updated = replace_block(original, block, text)
        except ValueError as error:
            raise SystemExit(f"{document}: {error}") from None
        with atomic_path(document, "the document") as tmp:
            tmp.write_text(updated, encoding="utf-8")


if __name__ == "__main__":
    main()
