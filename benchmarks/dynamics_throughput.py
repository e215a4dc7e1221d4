"""Throughput of the dynamics ensemble's hot paths, batched against a member-by-member Python loop.

Measures, in one run, on Hopper-sized synthetic data (obs 11, action 3) and the paper's ensemble (7 members of
4x200, SiLU, 5 elites):

- ensemble training: gradient steps of the Gaussian NLL, one minibatch of 256 per member, with Adam;
- model rollouts: ``model_rollout`` from 50k starts for 5 steps with the Hopper-v5 termination function and an
  ``MlpGruPolicy`` of default sizes (256x256 actor, GRU 128).

Each is timed twice: as the package computes it (one batched matmul per layer for all members) and as the same
computation done member by member, with a list of separate ``nn.Sequential`` MLPs holding the same weights. The
script checks that both give the same numbers, prints a markdown table and writes it, with a JSON of the raw
timings, to ``benchmarks/results/``.

    python benchmarks/dynamics_throughput.py [--device auto|cpu|cuda] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.utils import get_device
from torch import nn
from torch.nn import functional as F

import sb3_modap
from sb3_modap.common.data import OfflineData
from sb3_modap.common.dynamics import DynamicsEnsemble
from sb3_modap.common.recurrent.policies import MlpGruPolicy
from sb3_modap.common.rollout import model_rollout
from sb3_modap.common.termination import get_termination_fn
from sb3_modap.common.type_aliases import SegmentSamples

OBS_DIM, ACT_DIM = 11, 3
N_INIT_MODELS, N_MODELS = 7, 5
NET_ARCH = [200, 200, 200, 200]
RESULTS_DIR = Path(__file__).resolve().parent / "results"


# ---------------------------------------------------------------------------------------------------- set-up
def hopper_like_data(n: int, seed: int) -> OfflineData:
    """Synthetic transitions with Hopper's sizes and a healthy torso (height ~1.25, angle ~0), so that rollouts
    with the Hopper termination function run several steps."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, OBS_DIM)).astype(np.float32)
    obs[:, 0] = 1.25 + 0.05 * obs[:, 0]
    obs[:, 1] = 0.05 * obs[:, 1]
    actions = rng.uniform(-1, 1, size=(n, ACT_DIM)).astype(np.float32)
    mixing = rng.normal(scale=0.05, size=(OBS_DIM + ACT_DIM, OBS_DIM)).astype(np.float32)
    delta = np.concatenate([obs, actions], 1) @ mixing + 0.01 * rng.normal(size=(n, OBS_DIM)).astype(np.float32)
    delta[:, :2] *= 0.1
    rewards = (1.0 + obs[:, 5] - 0.1 * (actions**2).sum(1)).astype(np.float32)
    return OfflineData(
        observations=obs,
        actions=actions,
        rewards=rewards,
        next_observations=obs + delta,
        terminations=np.zeros(n, dtype=bool),
        truncations=np.zeros(n, dtype=bool),
        episode_index=np.zeros(n, dtype=np.int64),
        step_index=np.arange(n),
        episode_starts=np.array([0]),
        episode_lengths=np.array([n]),
    )


def member_mlps(ensemble: DynamicsEnsemble) -> nn.ModuleList:
    """One ``nn.Sequential`` per member, holding a copy of that member's weights."""
    mlps = nn.ModuleList()
    layers = [*ensemble.hidden_layers, ensemble.output_layer]
    for m in range(ensemble.n_init_models):
        modules: list[nn.Module] = []
        for i, layer in enumerate(layers):
            linear = nn.Linear(layer.weight.shape[1], layer.weight.shape[2])
            with th.no_grad():
                linear.weight.copy_(layer.weight[m].T)
                linear.bias.copy_(layer.bias[m, 0])
            modules.append(linear)
            if i < len(layers) - 1:
                modules.append(ensemble.activation_fn())
        mlps.append(nn.Sequential(*modules))
    return mlps.to(ensemble.device)


def looped_forward(
    ensemble: DynamicsEnsemble, mlps: nn.ModuleList, members: list[int], inputs: list[th.Tensor]
) -> tuple[th.Tensor, th.Tensor]:
    """``forward_normalized`` member by member: one MLP call per member on its own normalised inputs."""
    means, logstds = [], []
    for m, x in zip(members, inputs, strict=True):
        mean, logstd = mlps[m]((x - ensemble.input_mean) / ensemble.input_std).chunk(2, dim=-1)
        logstd = ensemble.max_logstd[0] - F.softplus(ensemble.max_logstd[0] - logstd)
        logstd = ensemble.min_logstd[0] + F.softplus(logstd - ensemble.min_logstd[0])
        means.append(mean)
        logstds.append(logstd)
    return th.stack(means), th.stack(logstds)  # (n_members, batch, obs_dim + 1)


def synchronize(device: th.device) -> None:
    if device.type == "cuda":
        th.cuda.synchronize(device)


def timed(fn: Callable[[], Any], device: th.device) -> tuple[float, Any]:
    synchronize(device)
    start = time.perf_counter()
    out = fn()
    synchronize(device)
    return time.perf_counter() - start, out


def timed_interleaved(
    fns: dict[str, Callable[[], Any]], device: th.device, repeats: int
) -> tuple[dict[str, list[float]], dict[str, Any]]:
    """Run the variants in turn, ``repeats`` rounds, so that load from other processes hits them alike.

    :return: the times of each variant, and the output of its first run
    """
    times: dict[str, list[float]] = {name: [] for name in fns}
    outputs = {}
    for _ in range(repeats):
        for name, fn in fns.items():
            elapsed, out = timed(fn, device)
            times[name].append(elapsed)
            outputs.setdefault(name, out)
    return times, outputs


# ---------------------------------------------------------------------------------------------------- training
def bench_training(data: OfflineData, device: th.device, steps: int, repeats: int, batch_size: int = 256) -> dict[str, Any]:
    th.manual_seed(0)
    ensemble = DynamicsEnsemble(OBS_DIM, ACT_DIM, N_INIT_MODELS, N_MODELS, net_arch=NET_ARCH, device=device)
    ensemble.set_normalizers(data)
    mlps = member_mlps(ensemble)
    looped_params = [*mlps.parameters(), ensemble.max_logstd, ensemble.min_logstd]
    # the same parameter groups as the ensemble's optimizer: weight decay on the layer weights only
    weights = [p for name, p in mlps.named_parameters() if name.endswith("weight")]
    biases = [p for name, p in mlps.named_parameters() if name.endswith("bias")]
    looped_optimizer = th.optim.Adam(
        [
            {"params": weights, "weight_decay": ensemble.weight_decay},
            {"params": [*biases, ensemble.max_logstd, ensemble.min_logstd], "weight_decay": 0.0},
        ],
        lr=ensemble.learning_rate,
    )
    tensors = [th.as_tensor(x, device=device) for x in (data.observations, data.actions, data.next_observations, data.rewards)]
    generator = th.Generator(device=device).manual_seed(0)

    def minibatch_index() -> th.Tensor:
        # one minibatch per member, as in ``fit``: (n_members, batch)
        return th.randint(data.n_transitions, (N_INIT_MODELS, batch_size), device=device, generator=generator)

    def batched_loss(idx: th.Tensor) -> th.Tensor:
        return ensemble.nll_loss(*(t[idx] for t in tensors), members="all")

    def looped_loss(idx: th.Tensor) -> th.Tensor:
        obs, actions, next_obs, rewards = (t[idx] for t in tensors)
        inputs = [th.cat([obs[m], actions[m]], -1) for m in range(N_INIT_MODELS)]
        mean, logstd = looped_forward(ensemble, mlps, list(range(N_INIT_MODELS)), inputs)
        target = ensemble.normalize_target(obs, next_obs, rewards)
        nll = (((mean - target) * th.exp(-logstd)) ** 2 + 2 * logstd).mean(dim=(1, 2)).sum()
        return nll + ensemble.logstd_bound_coef * (ensemble.max_logstd.sum() - ensemble.min_logstd.sum())

    # same weights, same minibatch: same loss
    idx = minibatch_index()
    with th.no_grad():
        loss_diff = float((batched_loss(idx) - looped_loss(idx)).abs())

    def batched_steps() -> None:
        for _ in range(steps):
            loss = batched_loss(minibatch_index())
            ensemble.optimizer.zero_grad()
            loss.backward()
            ensemble.optimizer.step()

    def looped_steps() -> None:
        for _ in range(steps):
            loss = looped_loss(minibatch_index())
            looped_optimizer.zero_grad()
            loss.backward()
            looped_optimizer.step()

    assert len(looped_params) == 2 * len(NET_ARCH) * N_INIT_MODELS + 2 * N_INIT_MODELS + 2
    fns = {"batched": batched_steps, "looped": looped_steps}
    for fn in fns.values():
        fn()  # warm-up
    all_times, _ = timed_interleaved(fns, device, repeats)
    results: dict[str, Any] = {}
    for name, times in all_times.items():
        best = min(times)
        results[name] = {"times_s": times, "samples_per_s": steps * batch_size / best, "ms_per_step": 1e3 * best / steps}
    results["loss_abs_diff"] = loss_diff
    results["steps"], results["batch_size"] = steps, batch_size
    return results


def bench_fit_epoch(data: OfflineData, device: th.device) -> dict[str, Any]:
    """One epoch of ``DynamicsEnsemble.fit`` end to end (minibatching, holdout evaluation, best-weight keeping)."""
    th.manual_seed(0)
    ensemble = DynamicsEnsemble(OBS_DIM, ACT_DIM, N_INIT_MODELS, N_MODELS, net_arch=NET_ARCH, max_epochs=1, device=device)
    elapsed, _ = timed(lambda: ensemble.fit(data, seed=0), device)
    n_train = data.n_transitions - int(data.n_transitions * ensemble.holdout_ratio)
    return {"times_s": [elapsed], "samples_per_s": n_train / elapsed, "n_train": n_train}


# ---------------------------------------------------------------------------------------------------- rollouts
def looped_model_rollout(
    policy: MlpGruPolicy,
    dynamics: DynamicsEnsemble,
    mlps: nn.ModuleList,
    start: SegmentSamples,
    rollout_length: int,
    termination_fn: Callable,
    obs_margin: float = 0.1,
    generator: th.Generator | None = None,
) -> SegmentSamples:
    """``model_rollout`` with the ensemble evaluated member by member (same draws, same order)."""
    obs = start.observations[:, 0]
    n, device = len(obs), obs.device
    width = dynamics.obs_high - dynamics.obs_low
    low, high = dynamics.obs_low - obs_margin * width, dynamics.obs_high + obs_margin * width
    elite_choice = th.randint(dynamics.n_models, (n,), device=device, generator=generator)
    rows = th.arange(n, device=device)
    elites = dynamics.elite_indices.tolist()
    previous, hidden = start.previous_actions, start.actor_hidden
    alive = th.ones(n, device=device)
    observations, actions, rewards, terminations, masks = [obs], [], [], [], []
    for _ in range(rollout_length):
        action, hidden = policy.actor.step(obs, previous, hidden)
        x = th.cat([obs, policy.unscale_action_tensor(action)], -1)
        mean, logstd = looped_forward(dynamics, mlps, elites, [x] * len(elites))
        chosen_mean, chosen_logstd = mean[elite_choice, rows], logstd[elite_choice, rows]
        noise = th.randn(chosen_mean.shape, device=device, generator=generator)
        next_obs, _ = dynamics.denormalize_target(obs, chosen_mean + th.exp(chosen_logstd) * noise)
        next_obs = next_obs.clamp(low, high)
        reward = dynamics.denormalize_target(obs, mean)[1].mean(0).clamp(dynamics.reward_low, dynamics.reward_high)
        terminated = termination_fn(obs, action, next_obs).float() * alive
        observations.append(next_obs)
        actions.append(action)
        rewards.append(reward)
        terminations.append(terminated)
        masks.append(alive)
        alive = alive * (1.0 - terminated)
        obs, previous = next_obs, action
    return SegmentSamples(
        observations=th.stack(observations, 1),
        actions=th.stack(actions, 1),
        previous_actions=start.previous_actions,
        rewards=th.stack(rewards, 1),
        terminations=th.stack(terminations, 1),
        masks=th.stack(masks, 1),
        actor_hidden=start.actor_hidden,
        critic_hidden=start.critic_hidden,
    )


def bench_rollout(data: OfflineData, device: th.device, n_starts: int, rollout_length: int, repeats: int) -> dict[str, Any]:
    th.manual_seed(0)
    ensemble = DynamicsEnsemble(OBS_DIM, ACT_DIM, N_INIT_MODELS, N_MODELS, net_arch=NET_ARCH, device=device)
    ensemble.set_normalizers(data)
    ensemble.eval()
    mlps = member_mlps(ensemble).eval()
    policy = MlpGruPolicy(
        spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32),
        spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32),
        lambda _: 3e-4,
    ).to(device)
    policy.set_training_mode(False)
    termination_fn = get_termination_fn("Hopper-v5")
    rng = np.random.default_rng(1)
    index = rng.integers(data.n_transitions, size=n_starts)
    obs = th.as_tensor(data.observations[index], device=device)
    hidden_size = policy.gru_hidden_size
    start = SegmentSamples(
        observations=obs[:, None],
        actions=th.zeros(n_starts, 1, ACT_DIM, device=device),
        previous_actions=th.as_tensor(data.actions[index], device=device),
        rewards=th.zeros(n_starts, 1, device=device),
        terminations=th.zeros(n_starts, 1, device=device),
        masks=th.ones(n_starts, 1, device=device),
        actor_hidden=0.1 * th.randn(n_starts, hidden_size, device=device),
        critic_hidden=0.1 * th.randn(n_starts, hidden_size, device=device),
    )

    def seeded(fn: Callable[[th.Generator], SegmentSamples]) -> Callable[[], SegmentSamples]:
        def run() -> SegmentSamples:
            th.manual_seed(1)
            with th.no_grad():
                return fn(th.Generator(device=device).manual_seed(2))

        return run

    # all starts in one pass: the same draws as the loop below
    batched = seeded(
        lambda g: model_rollout(policy, ensemble, start, rollout_length, termination_fn, generator=g, chunk_size=n_starts)[0]
    )
    # the default: on CPU, chunks of 4096 starts
    chunked = seeded(lambda g: model_rollout(policy, ensemble, start, rollout_length, termination_fn, generator=g)[0])
    looped = seeded(lambda g: looped_model_rollout(policy, ensemble, mlps, start, rollout_length, termination_fn, generator=g))

    def actor_only() -> None:
        previous, hidden, x = start.previous_actions, start.actor_hidden, obs
        with th.no_grad():
            for _ in range(rollout_length):
                previous, hidden = policy.actor.step(x, previous, hidden)

    all_times, outputs = timed_interleaved(
        {"batched": batched, "chunked": chunked, "looped": looped, "actor_only": actor_only}, device, repeats
    )
    # same weights, same draws: same segments (up to float rounding in the matmuls)
    a, b = outputs["batched"], outputs["looped"]
    agreement = {
        "obs_max_abs_diff": float((a.observations - b.observations).abs().max()),
        "reward_max_abs_diff": float((a.rewards - b.rewards).abs().max()),
        "masks_equal": bool(th.equal(a.masks, b.masks)),
        "valid_fraction": float(a.masks.mean()),
    }
    results: dict[str, Any] = {"agreement": agreement, "n_starts": n_starts, "rollout_length": rollout_length}
    transitions = n_starts * rollout_length
    for name, times in all_times.items():
        results[name] = {"times_s": times, "transitions_per_s": transitions / min(times), "s_per_rollout": min(times)}
    return results


# ---------------------------------------------------------------------------------------------------- report
def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_average() -> str:
    try:
        return f"{os.getloadavg()[0]:.1f}"
    except OSError:
        return "n/a"


def markdown(results: dict[str, Any]) -> str:
    env = results["environment"]
    train, fit, roll = results["training"], results["fit_epoch"], results["rollout"]
    agree = roll["agreement"]
    lines = [
        "# Dynamics ensemble throughput",
        "",
        f"{env['device_name']}, torch {env['torch']}, {env['threads']} thread(s), sb3-modap {env['sb3_modap']}"
        f"{' (quick run)' if results['quick'] else ''}. Ensemble: {N_INIT_MODELS} members of "
        f"{'x'.join(map(str, NET_ARCH))} (SiLU), {N_MODELS} elites; obs {OBS_DIM}, action {ACT_DIM}; "
        f"{results['n_transitions']:,} synthetic transitions. Best of {results['repeats']} timed runs, the variants taking "
        f"turns (training after a warm-up). Load average (1 min) before/after: {env['load_before']}/{env['load_after']}.",
        "",
        "| workload | batched (one matmul per layer) | member-by-member loop | speed-up |",
        "| --- | ---: | ---: | ---: |",
        f"| ensemble training, samples/s (batch {train['batch_size']} per member, Adam; {train['steps']} steps) "
        f"| {train['batched']['samples_per_s']:,.0f} ({train['batched']['ms_per_step']:.1f} ms/step) "
        f"| {train['looped']['samples_per_s']:,.0f} ({train['looped']['ms_per_step']:.1f} ms/step) "
        f"| {train['batched']['samples_per_s'] / train['looped']['samples_per_s']:.2f}x |",
        f"| model rollouts, transitions/s ({roll['n_starts']:,} starts x {roll['rollout_length']} steps, Hopper-v5 "
        f"termination, default MlpGruPolicy) | {roll['batched']['transitions_per_s']:,.0f} "
        f"({roll['batched']['s_per_rollout']:.2f} s/rollout) | {roll['looped']['transitions_per_s']:,.0f} "
        f"({roll['looped']['s_per_rollout']:.2f} s/rollout) "
        f"| {roll['batched']['transitions_per_s'] / roll['looped']['transitions_per_s']:.2f}x |",
        f"| model rollouts as `model_rollout` runs them by default (chunks of 4096 starts on CPU, one pass on GPU) "
        f"| {roll['chunked']['transitions_per_s']:,.0f} ({roll['chunked']['s_per_rollout']:.2f} s/rollout) "
        f"| {roll['looped']['transitions_per_s']:,.0f} ({roll['looped']['s_per_rollout']:.2f} s/rollout) "
        f"| {roll['chunked']['transitions_per_s'] / roll['looped']['transitions_per_s']:.2f}x |",
        "",
        f"- `DynamicsEnsemble.fit`, one epoch end to end (holdout evaluation included): {fit['samples_per_s']:,.0f} "
        f"samples/s ({fit['n_train']:,} training transitions in {fit['times_s'][0]:.1f} s).",
        f"- The actor alone (GRU step + MLP, same starts and steps) takes {roll['actor_only']['s_per_rollout']:.2f} s of the "
        f"{roll['batched']['s_per_rollout']:.2f} s rollout.",
        f"- Same computation: training loss |batched - loop| = {train['loss_abs_diff']:.1e}; rollouts from the same seeds: "
        f"max |obs diff| = {agree['obs_max_abs_diff']:.1e}, max |reward diff| = {agree['reward_max_abs_diff']:.1e}, masks "
        f"{'equal' if agree['masks_equal'] else 'DIFFERENT'}; {100 * agree['valid_fraction']:.0f}% of rollout steps valid "
        "(before termination).",
        "- samples/s: training transitions per second, each used by all members (one epoch of N transitions takes "
        "N / rate seconds); transitions/s: rollout steps generated per second (starts x steps / time).",
        "",
        f"Command: `{results['command']}`",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="auto", help="torch device: auto (CUDA when available), cpu, cuda")
    parser.add_argument("--quick", action="store_true", help="a smaller run (a few seconds) to check the script")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's, OMP_NUM_THREADS)")
    parser.add_argument("--output-dir", type=Path, default=RESULTS_DIR, help="where the .md and .json go")
    args = parser.parse_args()
    if args.threads is not None:
        th.set_num_threads(args.threads)
    device = get_device(args.device)
    if args.quick:
        n_transitions, train_steps, n_starts, repeats = 20_000, 10, 5_000, 2
    else:
        n_transitions, train_steps, n_starts, repeats = 100_000, 50, 50_000, 3
    rollout_length = 5

    data = hopper_like_data(n_transitions, seed=0)
    results: dict[str, Any] = {
        "quick": args.quick,
        "repeats": repeats,
        "n_transitions": n_transitions,
        "command": "python benchmarks/dynamics_throughput.py"
        + (f" --device {args.device}" if args.device != "auto" else "")
        + (" --quick" if args.quick else "")
        + (f" --threads {args.threads}" if args.threads is not None else ""),
        "environment": {
            "device": str(device),
            "device_name": th.cuda.get_device_name(device) if device.type == "cuda" else f"CPU: {cpu_name()}",
            "threads": th.get_num_threads(),
            "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
            "torch": th.__version__,
            "sb3_modap": sb3_modap.__version__,
            "python": platform.python_version(),
            "load_before": load_average(),
        },
    }
    start = time.perf_counter()
    print(f"training ({train_steps} steps x {repeats} runs, batched and looped) ...", flush=True)
    results["training"] = bench_training(data, device, train_steps, repeats)
    print("fit, one epoch ...", flush=True)
    results["fit_epoch"] = bench_fit_epoch(data, device)
    print(f"rollouts ({n_starts} starts x {rollout_length} steps x {repeats} runs, batched and looped) ...", flush=True)
    results["rollout"] = bench_rollout(data, device, n_starts, rollout_length, repeats)
    results["total_s"] = time.perf_counter() - start
    results["environment"]["load_after"] = load_average()

    table = markdown(results)
    print()
    print(table)
    args.output_dir.mkdir(parents=True, exist_ok=True)
    stem = "dynamics_throughput" + ("_quick" if args.quick else "")
    (args.output_dir / f"{stem}.md").write_text(table)
    (args.output_dir / f"{stem}.json").write_text(json.dumps(results, indent=2))
    print(f"written to {args.output_dir / stem}.md and .json ({results['total_s']:.0f} s)")


if __name__ == "__main__":
    main()
