"""Does ``torch.compile`` pay for the SAC update on this machine? Eager against compiled, in the same process.

Two ways of compiling, at the CPU protocol's policy sizes (128x128, GRU 64, batch 128 segments x k = 5) on a Hopper-v5
dataset, each against eager in alternated rounds of one model:

- ``--what update`` (default): ``MoDAP(compile_update=True)``, the update's three graphs (actor pass, critic loss,
  actor loss) compiled whole, the GRUs traced;
- ``--what modules``: the actor, critic and target critic compiled in place (``nn.Module.compile``), the losses eager.

Writes ``results/compile_probe[_modules][_allow_rnn][_cuda].{md,json}``::

    OMP_NUM_THREADS=1 python benchmarks/compile_probe.py --dataset local/hopper/medium-v0 [--what modules] [--device cuda]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch as th
import torch._dynamo as dynamo
from stable_baselines3.common.logger import configure

from sb3_modap import MoDAP

RESULTS = Path(__file__).resolve().parent / "results"
COMPILED = {"update": "the update's three graphs, compile_update=True", "modules": "actor, critic, target modules"}


def updates_per_second(model: MoDAP, calls: int) -> float:
    model.train(gradient_steps=1, batch_size=model.batch_size)  # warm-up (and, compiled, the compilation)
    if model.device.type == "cuda":
        th.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(calls):
        model.train(gradient_steps=1, batch_size=model.batch_size)
    if model.device.type == "cuda":
        th.cuda.synchronize()
    return calls / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="local/hopper/medium-v0")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--calls", type=int, default=40, help="SAC updates per timing")
    parser.add_argument("--rounds", type=int, default=6, help="alternated eager / compiled rounds")
    parser.add_argument("--what", choices=("update", "modules"), default="update", help="what is compiled")
    parser.add_argument(
        "--allow-rnn", action="store_true", help="with --what modules: let dynamo trace the GRUs "
        "(torch._dynamo.config.allow_rnn) instead of breaking the graph at each",
    )  # fmt: skip
    args = parser.parse_args()
    dynamo.config.allow_rnn = args.allow_rnn
    th.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    model = MoDAP(
        "MlpGruPolicy", None, dataset=args.dataset, batch_size=128, rollout_batch_size=500, seed=0, device=args.device,
        policy_kwargs=dict(net_arch=[128, 128], gru_hidden_size=64), dynamics_kwargs=dict(net_arch=[64, 64]),
    )  # fmt: skip
    model.set_logger(configure(None, []))
    data = model.real_buffer.data
    model.dynamics.set_normalizers(data)  # unfitted weights: the update's cost does not depend on them
    model.dynamics.set_holdout_errors(data, np.arange(min(1000, data.n_transitions)))
    model._generate_rollouts()
    load_before = os.getloadavg()[0]
    modules = (model.policy.actor, model.policy.critic, model.policy.critic_target)
    start = time.perf_counter()
    if args.what == "update":
        model.compile_update = True
    else:
        for module in modules:
            module.compile()
    model.train(gradient_steps=1, batch_size=model.batch_size)
    compile_s = time.perf_counter() - start
    compiled_calls = [module._compiled_call_impl for module in modules]

    def set_compiled(on: bool) -> None:
        if args.what == "update":
            model.compile_update = on  # the compiled graphs stay cached on the model
            return
        for module, call in zip(modules, compiled_calls, strict=True):
            module._compiled_call_impl = call if on else None  # nn.Module.compile's switch

    # alternated rounds (eager, compiled, compiled, eager, ...): a load that drifts shows as disagreeing rounds
    rounds: list[tuple[float, float]] = []
    for index in range(args.rounds):
        order = (False, True) if index % 2 == 0 else (True, False)
        rates = {}
        for on in order:
            set_compiled(on)
            rates[on] = updates_per_second(model, args.calls)
        rounds.append((rates[False], rates[True]))
    ratios = sorted(c / e for e, c in rounds)
    eager, compiled = float(np.median([e for e, _ in rounds])), float(np.median([c for _, c in rounds]))
    result = dict(
        device=str(model.device), threads=th.get_num_threads(), torch=th.__version__, eager_updates_per_s=eager,
        compiled_updates_per_s=compiled, ratio=float(np.median(ratios)), round_ratios=ratios, compile_s=compile_s,
        what=args.what, allow_rnn=args.allow_rnn, load_average=[load_before, os.getloadavg()[0]],
    )  # fmt: skip
    table = (
        f"Device {result['device']}, {result['threads']} thread(s), torch {th.__version__}, load average "
        f"{load_before:.2f} / {os.getloadavg()[0]:.2f} (before / after); {args.calls} SAC updates each, same process.\n\n"
        "| SAC update | updates/s |\n| --- | ---: |\n"
        f"| eager | {eager:.1f} |\n| compiled ({COMPILED[args.what]}) | {compiled:.1f} |\n"
        f"| compiled / eager, median of {args.rounds} alternated rounds (all rounds) | {result['ratio']:.2f}x "
        f"({', '.join(f'{r:.2f}' for r in ratios)}) |\n"
        f"| compilation and first update | {compile_s:.0f} s |\n"
    )
    print(table)
    suffix = ("_modules" if args.what == "modules" else "") + ("_allow_rnn" if args.allow_rnn else "")
    suffix += "_cuda" if model.device.type == "cuda" else ""
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"compile_probe{suffix}.md").write_text(table)
    (RESULTS / f"compile_probe{suffix}.json").write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
