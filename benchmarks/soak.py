"""Soak run: MoDAP on the embedded Pendulum dataset at the zoo's defaults, for a fixed wall-clock budget, on the CPU.

``--settings zoo`` (the default) takes the ``Pendulum-v1`` entry of ``zoo_configs/modap.yml``, the settings
``python -m sb3_modap.train --env Pendulum-v1`` trains with; ``--settings library`` uses ``MoDAP``'s own defaults
(the paper's D4RL sizes: 50k rollouts per 1000 steps, 4x200 models), far slower on a CPU.

At every log dump (every ``--log-interval`` gradient steps) it checks that every logged ``train/``, ``rollout/``
and ``dynamics/`` value and every trained weight is finite, and records the resident set size (current and peak)
of the process. The model-rollout buffer holds ``model_retain_iterations`` iterations of segments: once it is full
the memory must stay flat, so the script reports the peak RSS growth between the first log after the buffer filled
and the end. It prints a markdown table and writes it, with a JSON of every sample and the load average, to
``benchmarks/results/soak.{md,json}``.

    OMP_NUM_THREADS=1 python benchmarks/soak.py [--settings zoo|library] [--minutes 10] [--steps 20000] [--quick]

``--quick`` (under a minute) checks the script with small sizes and writes ``soak_quick.*``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import time
from pathlib import Path
from typing import Any

import torch as th
import yaml
from stable_baselines3.common.callbacks import BaseCallback

import sb3_modap
from sb3_modap import MoDAP
from sb3_modap.common.divergence import non_finite_tensors
from sb3_modap.zoo import default_conf_file

DATASET = "sb3-modap/pendulum/medium-v0"
RESULTS_DIR = Path(__file__).resolve().parent / "results"
QUICK = dict(
    rollout_batch_size=500,
    rollout_freq=50,
    batch_size=32,
    model_update_steps=2,
    diversity_batch_size=32,
    policy_kwargs=dict(net_arch=[32], gru_hidden_size=16),
    dynamics_kwargs=dict(net_arch=[32], max_epochs=3),
)


def zoo_settings() -> dict[str, Any]:
    """MoDAP's keyword arguments in the zoo's ``Pendulum-v1`` entry (without what rl_zoo3 itself reads)."""
    entry = yaml.safe_load(default_conf_file().read_text())["Pendulum-v1"]
    return {k: v for k, v in entry.items() if k not in ("n_timesteps", "policy", "dataset", "normalize")}


def rss_mb() -> tuple[float, float]:
    """The current and the peak resident set size of this process, in MiB (from ``/proc``, else ``getrusage``)."""
    try:
        fields = dict(line.split(":", 1) for line in Path("/proc/self/status").read_text().splitlines() if ":" in line)
        return int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024
    except (OSError, KeyError, ValueError):
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        return peak, peak


class SoakMonitor(BaseCallback):
    """
    Every ``interval`` gradient steps: finiteness of the logged values and the weights, RSS, buffer fill.

    :param interval: gradient steps between samples (the log interval)
    :param deadline: ``time.time()`` at which training stops
    """

    def __init__(self, interval: int, deadline: float):
        super().__init__()
        self.interval, self.deadline = interval, deadline
        self.samples: list[dict[str, Any]] = []
        self.start = time.time()

    def _on_step(self) -> bool:
        if self.model.num_timesteps % self.interval:
            return True
        model: MoDAP = self.model  # type: ignore[assignment]
        logged = {k: v for k, v in model.logger.name_to_value.items() if k.startswith(("train/", "rollout/", "dynamics/"))}
        bad_values = sorted(k for k, v in logged.items() if isinstance(v, float | int) and not math.isfinite(v))
        bad_weights = non_finite_tensors(model._named_weights())
        rss, peak = rss_mb()
        buffer = model.model_buffer
        self.samples.append(
            {
                "step": model.num_timesteps,
                "iteration": model._iteration,
                "elapsed_s": round(time.time() - self.start, 1),
                "rss_mb": round(rss, 1),
                "peak_rss_mb": round(peak, 1),
                "buffer_segments": 0 if buffer is None else len(buffer),
                "buffer_full": bool(buffer is not None and buffer.full),
                "finite": not bad_values and not bad_weights,
                "non_finite": bad_values + bad_weights,
                "critic_loss": logged.get("train/critic_loss"),
            }
        )
        s = self.samples[-1]
        print(
            f"step {s['step']:>6} it {s['iteration']:>3} {s['elapsed_s']:>7.1f}s rss {s['rss_mb']:>7.1f} MiB "
            f"peak {s['peak_rss_mb']:>7.1f} MiB buffer {s['buffer_segments']:>7} finite {s['finite']}",
            flush=True,
        )
        if bad_values or bad_weights:
            print(f"non-finite: {bad_values + bad_weights}", flush=True)
            return False
        return time.time() < self.deadline


def summarize(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Peak RSS growth once the model buffer is full (``None`` when it never filled)."""
    full = [s for s in samples if s["buffer_full"]]
    summary: dict[str, Any] = {
        "all_finite": all(s["finite"] for s in samples),
        "samples": len(samples),
        "peak_rss_mb": max((s["peak_rss_mb"] for s in samples), default=None),
        "buffer_full_at_step": full[0]["step"] if full else None,
    }
    if len(full) >= 2:
        first, last = full[0], full[-1]
        summary["peak_rss_after_fill_mb"] = (first["peak_rss_mb"], last["peak_rss_mb"])
        summary["peak_rss_growth_after_fill_mb"] = round(last["peak_rss_mb"] - first["peak_rss_mb"], 1)
        summary["rss_growth_after_fill_mb"] = round(last["rss_mb"] - first["rss_mb"], 1)
        summary["steps_after_fill"] = last["step"] - first["step"]
    return summary


def markdown(result: dict[str, Any]) -> str:
    summary, samples = result["summary"], result["samples"]
    lines = [
        f"# Soak: MoDAP ({result['settings']} settings) on {result['dataset']} ({result['device']}, "
        f"{result['threads']} torch thread(s))",
        "",
        f"{result['steps_done']} gradient steps ({result['iterations']} iterations) in {result['train_s']:.0f} s "
        f"after {result['pretrain_s']:.0f} s of ensemble pre-training; load average {result['loadavg_start']} at the "
        f"start, {result['loadavg_end']} at the end; sb3-modap {result['version']}, torch {result['torch']}.",
        "",
        f"- every log finite (losses, rollout and model statistics, weights): **{summary['all_finite']}**",
        f"- model buffer full from step {summary['buffer_full_at_step']}",
    ]
    if "peak_rss_growth_after_fill_mb" in summary:
        lines.append(
            f"- peak RSS after the buffer filled: {summary['peak_rss_after_fill_mb'][0]:.1f} -> "
            f"{summary['peak_rss_after_fill_mb'][1]:.1f} MiB (growth {summary['peak_rss_growth_after_fill_mb']:+.1f} MiB "
            f"over {summary['steps_after_fill']} steps; current RSS {summary['rss_growth_after_fill_mb']:+.1f} MiB)"
        )
    lines += [
        "",
        "| step | iteration | elapsed (s) | RSS (MiB) | peak RSS (MiB) | buffer segments | finite |",
        "|---|---|---|---|---|---|---|",
    ]
    lines += [
        f"| {s['step']} | {s['iteration']} | {s['elapsed_s']} | {s['rss_mb']} | {s['peak_rss_mb']} | "
        f"{s['buffer_segments']} | {s['finite']} |"
        for s in samples
    ]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="wall-clock budget of the training (default 10)")
    parser.add_argument("--steps", type=int, default=20_000, help="gradient steps at most (default 20000)")
    parser.add_argument("--settings", choices=("zoo", "library"), default="zoo", help="zoo (default) or library defaults")
    parser.add_argument("--log-interval", type=int, help="gradient steps between checks (default: rollout_freq)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="small sizes, about a minute: checks the script")
    args = parser.parse_args()
    th.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    kwargs: dict[str, Any] = dict(QUICK) if args.quick else zoo_settings() if args.settings == "zoo" else {}
    log_interval = args.log_interval or int(kwargs.get("rollout_freq", 1000))
    loadavg_start = [round(x, 2) for x in os.getloadavg()]
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=DATASET, seed=args.seed, device="cpu", **kwargs)
    start = time.time()
    model.pretrain_dynamics()
    pretrain_s = time.time() - start
    budget = 1.0 if args.quick else args.minutes
    monitor = SoakMonitor(log_interval, deadline=time.time() + 60 * budget)
    start = time.time()
    model.learn(400 if args.quick else args.steps, callback=monitor, log_interval=log_interval)
    train_s = time.time() - start
    result = {
        "dataset": DATASET,
        "device": "cpu",
        "threads": th.get_num_threads(),
        "settings": "quick" if args.quick else args.settings,
        "kwargs": {k: str(v) for k, v in kwargs.items()},
        "steps_done": model.num_timesteps,
        "iterations": model._iteration,
        "pretrain_s": round(pretrain_s, 1),
        "train_s": round(train_s, 1),
        "loadavg_start": loadavg_start,
        "loadavg_end": [round(x, 2) for x in os.getloadavg()],
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "version": sb3_modap.__version__,
        "torch": th.__version__,
        "samples": monitor.samples,
    }
    result["summary"] = summarize(monitor.samples)
    table = markdown(result)
    print(table)
    name = "soak_quick" if args.quick else "soak"
    RESULTS_DIR.mkdir(exist_ok=True)
    (RESULTS_DIR / f"{name}.md").write_text(table)
    (RESULTS_DIR / f"{name}.json").write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
