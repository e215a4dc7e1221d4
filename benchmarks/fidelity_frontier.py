"""Fidelity against diversity of the MI regulariser, per elite and per dimension, over ``fidelity_coef`` (and λ).

From one pre-trained ensemble, MoDAP is trained with each setting and with frozen models (``None``); then, through
``model.dynamics.predict``:

- **fidelity**: each elite's MSE on data transitions, per dimension of the next state, over the frozen elite's (the
  worst elite-dimension is reported: ``<= 1.25`` is the target);
- **off-support disagreement**: against the frozen models', where the data say nothing: on ``synthetic``, the data's
  states with actions the data never took (standardised by the data's variance of each dimension); on
  ``pendulum``, the states of the frozen models' rollouts (``DynamicsEnsemble.disagreement``).

Data: ``synthetic`` is the test set with one precise and one noisy dimension (``tests/test_fidelity.py``);
``pendulum`` the embedded Pendulum set. One seed, small networks: about a minute per setting on one CPU thread.

    python benchmarks/fidelity_frontier.py synthetic [--coefs 0 1 3 10 30] [--lambdas 1.5]
    python benchmarks/fidelity_frontier.py pendulum [--coefs 0 0.3 1] [--lambdas 1.5 4]

writes ``benchmarks/results/fidelity_frontier_<data>.{md,json}`` with the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch as th

from sb3_modap import MoDAP
from sb3_modap.common.embedded import EMBEDDED_DATASETS

RESULTS_DIR = Path(__file__).resolve().parent / "results"
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

# both with the policy of the recorded tables (MoDAP's defaults before 0.2.0: real_ratio 0.05, no actor BC term)
PAPER_POLICY = dict(real_ratio=0.05, actor_bc_coef=0.0, actor_average_tau=0.0)
SETTINGS = {
    "synthetic": dict(
        n_models=3, n_init_models=4, rollout_length=5, rollout_batch_size=500, rollout_freq=100, batch_size=64,
        diversity_batch_size=128, model_update_steps=40, policy_kwargs=dict(net_arch=[32, 32], gru_hidden_size=8),
    ),
    "pendulum": dict(
        n_models=3, n_init_models=4, rollout_batch_size=1000, rollout_freq=150, batch_size=128, model_update_steps=50,
        diversity_batch_size=200, policy_kwargs=dict(net_arch=[64, 64], gru_hidden_size=16),
    ),
}  # fmt: skip
STEPS = {"synthetic": 501, "pendulum": 601}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", choices=sorted(SETTINGS))
    parser.add_argument("--coefs", type=float, nargs="+", default=[0.0, 0.3, 1.0, 3.0, 10.0, 30.0])
    parser.add_argument("--lambdas", type=float, nargs="+", default=[1.5])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--regularizer", default="mi", choices=["mi", "mi_whitened", "disagreement"], help="MoDAP's diversity_regularizer"
    )
    args = parser.parse_args()
    th.set_num_threads(1)
    settings = {**SETTINGS[args.data], **PAPER_POLICY, "seed": args.seed, "device": "cpu"}
    if args.data == "synthetic":
        from test_fidelity import precise_and_noisy_dataset

        dataset: object = precise_and_noisy_dataset()
        dynamics_kwargs = dict(net_arch=[64, 64])
    else:
        dataset, dynamics_kwargs = EMBEDDED_DATASETS["Pendulum-v1"], dict(net_arch=[64, 64], max_epochs=30)
    folder = tempfile.mkdtemp()
    pretrained = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, dynamics_kwargs=dynamics_kwargs, **settings)
    pretrained.pretrain_dynamics()
    pretrained.dynamics.save(os.path.join(folder, "ensemble.pt"))

    def trained(**kwargs: object) -> MoDAP:
        model = MoDAP(
            "MlpGruPolicy", "Pendulum-v1", dataset=dataset, dynamics=os.path.join(folder, "ensemble.pt"), **settings, **kwargs
        )
        model.learn(STEPS[args.data])
        return model

    frozen = trained(diversity_regularizer=None)
    data = frozen.real_buffer.data
    index = np.random.default_rng(1).choice(data.n_transitions, min(3000, data.n_transitions), replace=False)
    obs, actions, next_obs = data.observations[index], data.actions[index], data.next_observations[index]
    if args.data == "synthetic":
        magnitude = np.random.default_rng(2).uniform(1.2, 2.0, (len(obs), 1))
        off_actions = (magnitude * np.sign(np.random.default_rng(3).normal(size=(len(obs), 1)))).astype(np.float32)
        data_var = data.observations.var(0)

        def off_support(model: MoDAP) -> float:
            mean, _ = model.dynamics.predict(obs, off_actions)
            return float((mean[:, :, :-1].var(0) / data_var).mean())

    else:
        segments = frozen.model_buffer.sample(2000, generator=th.Generator().manual_seed(0))
        off_obs, off_act = segments.observations[:, 1:].reshape(-1, 3), segments.actions.reshape(-1, 1) * 2.0

        def off_support(model: MoDAP) -> float:
            return model.dynamics.disagreement(off_obs, off_act).mean().item()

    def elite_mse(model: MoDAP) -> np.ndarray:
        mean, _ = model.dynamics.predict(obs, actions)
        return ((mean[:, :, :-1] - next_obs) ** 2).mean(1)

    frozen_mse, frozen_off = elite_mse(frozen), off_support(frozen)
    rows = []
    for lam in args.lambdas:
        for coef in args.coefs:
            model = trained(diversity_regularizer=args.regularizer, diversity_coef=lam, fidelity_coef=coef)
            ratio = elite_mse(model) / frozen_mse
            rows.append(
                {"diversity_coef": lam, "fidelity_coef": coef, "worst_ratio": float(ratio.max()),
                 "worst_ratio_by_dim": ratio.max(0).tolist(), "off_support_ratio": off_support(model) / frozen_off,
                 "logged_fidelity_worst_ratio": model.dynamics_stats.get("fidelity_worst_ratio")}
            )  # fmt: skip
            print(rows[-1], flush=True)
    load = os.getloadavg()
    lines = [
        f"# Fidelity against diversity: {args.data}, {args.regularizer} (seed {args.seed}, load average {load[0]:.2f})", "",
        "| λ | fidelity_coef | worst per-elite, per-dimension MSE ratio | per dimension | off-support disagreement |",
        "| ---: | ---: | ---: | --- | ---: |",
    ]  # fmt: skip
    for row in rows:
        dims = " ".join(f"{r:.3f}" for r in row["worst_ratio_by_dim"])
        lines.append(
            f"| {row['diversity_coef']:g} | {row['fidelity_coef']:g} | {row['worst_ratio']:.3f} | {dims} |"
            f" x{row['off_support_ratio']:.2f} |"
        )
    RESULTS_DIR.mkdir(exist_ok=True)
    stem = RESULTS_DIR / f"fidelity_frontier_{args.data}{'' if args.regularizer == 'mi' else '_' + args.regularizer}"
    stem.with_suffix(".md").write_text("\n".join(lines) + "\n")
    stem.with_suffix(".json").write_text(json.dumps({"rows": rows, "load_average": load, "time": time.time()}, indent=1))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
