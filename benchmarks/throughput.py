"""Throughput of one MoDAP iteration, each part beside a reference measured in the same run.

At the paper's sizes (actor and critics 256x256, GRU 128, minibatch 256 segments x k = 5, 5 of 7 elites of 4x200,
Hopper-sized data: obs 11, action 3), on synthetic data, one process:

- **SAC update**: ``MoDAP.train(1)`` against a plain-torch MAPLE-shaped GRU-SAC update of the same sizes (one GRU
  per encoder, two Q MLPs, target critics, Adam, learned entropy), run alternately;
- **rollouts**: ``model_rollout`` from ``rollout_batch_size`` starts for k steps (transitions/s);
- **model update**: one iteration's ``L_MLE + lambda L_div`` steps at the defaults (MoDAP) and the frozen-model
  probe (MAPLE-mode);
- **iteration** (``rollout_freq`` SAC updates + rollouts + model update) of MoDAP against MAPLE-mode, from the parts,
  and the projected hours for 1M updates;
- **roofline**: the matrix-product FLOPs of each part (torch.profiler's count) against the FLOP/s of one large
  matrix product of that part's main shape, timed in the same run: how far the part is from the hardware's own
  limit, so the fastest any implementation of the same computation could run.

    python benchmarks/throughput.py [--sizes paper|cpu|quick] [--device cpu|cuda]

``--sizes cpu`` is the benchmark suite's ``cpu`` protocol (128x128, GRU 64, minibatch 128, 1,000 rollout starts,
20 model update steps of 256 diversity starts); ``quick`` only checks the script. Writes
``benchmarks/results/throughput[_cpu|_quick][_cuda].{md,json}`` with the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import minari
import numpy as np
import torch as th
from minari.data_collector import EpisodeBuffer
from stable_baselines3.common.logger import configure
from torch import nn
from torch.profiler import ProfilerActivity, profile

from sb3_modap import MoDAP
from sb3_modap.common.rollout import model_rollout

OBS_DIM, ACT_DIM = 11, 3
# the paper's D4RL sizes, the suite's cpu protocol, and a check of the script
SIZES: dict[str, dict[str, Any]] = {
    "paper": dict(net_arch=[256, 256], gru_hidden_size=128, batch_size=256, rollout_batch_size=50_000,
                  model_update_steps=50, diversity_batch_size=128),
    "cpu": dict(net_arch=[128, 128], gru_hidden_size=64, batch_size=128, rollout_batch_size=1000,
                model_update_steps=20, diversity_batch_size=256),
    "quick": dict(net_arch=[64, 64], gru_hidden_size=32, batch_size=64, rollout_batch_size=2000,
                  model_update_steps=50, diversity_batch_size=128),
}  # fmt: skip
RESULTS_DIR = Path(__file__).resolve().parent / "results"


class PlainGruSac(nn.Module):
    """The reference: a GRU-SAC update written directly in torch, with nothing but what the update needs."""

    def __init__(self, hidden: int, net_arch: list[int], device: th.device):
        super().__init__()

        def mlp(inputs: int, outputs: int) -> nn.Sequential:
            layers: list[nn.Module] = []
            for size in net_arch:
                layers += [nn.Linear(inputs, size), nn.ReLU()]
                inputs = size
            return nn.Sequential(*layers, nn.Linear(inputs, outputs))

        self.actor_gru = nn.GRU(OBS_DIM + ACT_DIM, hidden, batch_first=True)
        self.actor = mlp(OBS_DIM + hidden, 2 * ACT_DIM)
        self.critic_gru = nn.GRU(OBS_DIM + ACT_DIM, hidden, batch_first=True)
        self.q1, self.q2 = mlp(OBS_DIM + hidden + ACT_DIM, 1), mlp(OBS_DIM + hidden + ACT_DIM, 1)
        self.target_gru = nn.GRU(OBS_DIM + ACT_DIM, hidden, batch_first=True)
        self.target_q1, self.target_q2 = mlp(OBS_DIM + hidden + ACT_DIM, 1), mlp(OBS_DIM + hidden + ACT_DIM, 1)
        self.log_alpha = nn.Parameter(th.zeros(1))
        self.to(device)
        critic = [*self.critic_gru.parameters(), *self.q1.parameters(), *self.q2.parameters()]
        self.actor_optimizer = th.optim.Adam([*self.actor_gru.parameters(), *self.actor.parameters()], lr=3e-4)
        self.critic_optimizer = th.optim.Adam(critic, lr=3e-4)
        self.alpha_optimizer = th.optim.Adam([self.log_alpha], lr=3e-4)

    def sample(self, features: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        mean, log_std = self.actor(features).chunk(2, -1)
        std = log_std.clamp(-20, 2).exp()
        u = mean + std * th.randn_like(mean)
        action = th.tanh(u)
        log_prob = (-0.5 * ((u - mean) / std) ** 2 - log_std.clamp(-20, 2) - 0.5 * np.log(2 * np.pi)).sum(-1)
        return action, log_prob - th.log(1 - action**2 + 1e-6).sum(-1)

    def update(self, obs: th.Tensor, actions: th.Tensor, previous: th.Tensor, rewards: th.Tensor, mask: th.Tensor) -> None:
        """``obs`` (B, k + 1, obs), ``actions`` (B, k, act), ``previous`` (B, act), ``rewards``/``mask`` (B, k)."""
        inputs = th.cat([obs, th.cat([previous.unsqueeze(1), actions], 1)], -1)
        z_actor, _ = self.actor_gru(inputs)
        z_critic, _ = self.critic_gru(inputs)
        features = th.cat([obs, z_actor], -1)
        pi, log_prob = self.sample(features[:, :-1])
        alpha = self.log_alpha.exp().detach()
        alpha_loss = -(self.log_alpha * (log_prob.detach() - ACT_DIM)).mean()
        self.alpha_optimizer.zero_grad()
        alpha_loss.backward()
        self.alpha_optimizer.step()
        with th.no_grad():
            next_pi, next_log_prob = self.sample(features[:, 1:])
            z_target, _ = self.target_gru(inputs)
            target_in = th.cat([obs[:, 1:], z_target[:, 1:], next_pi], -1)
            next_q = th.min(self.target_q1(target_in), self.target_q2(target_in)).squeeze(-1) - alpha * next_log_prob
            target = rewards + 0.99 * next_q
        critic_in = th.cat([obs[:, :-1], z_critic[:, :-1], actions], -1)
        critic_loss = sum((((q(critic_in).squeeze(-1) - target) ** 2) * mask).mean() for q in (self.q1, self.q2))
        self.critic_optimizer.zero_grad()
        critic_loss.backward()  # type: ignore[union-attr]
        self.critic_optimizer.step()
        actor_in = th.cat([obs[:, :-1], z_critic[:, :-1].detach(), pi], -1)
        actor_loss = ((alpha * log_prob - th.min(self.q1(actor_in), self.q2(actor_in)).squeeze(-1)) * mask).mean()
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        self.actor_optimizer.step()
        with th.no_grad():
            for net, target_net in ((self.critic_gru, self.target_gru), (self.q1, self.target_q1), (self.q2, self.target_q2)):
                for param, target_param in zip(net.parameters(), target_net.parameters()):
                    target_param.mul_(0.995).add_(param, alpha=0.005)


def synthetic_dataset(n_episodes: int, length: int, seed: int) -> minari.MinariDataset:
    """Hopper-v5-shaped episodes with a healthy torso, so that rollouts with Hopper's termination run k steps."""
    rng = np.random.default_rng(seed)
    buffers = []
    for i in range(n_episodes):
        obs = 0.1 * rng.normal(size=(length + 1, OBS_DIM))
        obs[:, 0] += 1.25
        buffers.append(
            EpisodeBuffer(
                id=i, observations=obs.astype(np.float32), actions=rng.uniform(-1, 1, (length, ACT_DIM)).astype(np.float32),
                rewards=rng.normal(1.0, 0.1, length), terminations=np.zeros(length, bool),
                truncations=np.eye(length, dtype=bool)[-1], infos={},
            )
        )  # fmt: skip
    return minari.create_dataset_from_buffers(
        f"bench/hopper/synthetic{seed}-v0", buffers, env="Hopper-v5", algorithm_name="synthetic"
    )


def reference_fit_epoch(ensemble, data, batch_size: int = 256) -> None:
    """One epoch as 0.1.0's ``fit`` ran it: four gathers, normalisation and a host synchronisation per minibatch."""
    rng = np.random.default_rng(0)
    train = ensemble._tensors(data, np.arange(data.n_transitions))
    order = th.as_tensor(np.argsort(rng.random((ensemble.n_init_models, data.n_transitions)), axis=1), device=ensemble.device)
    for start in range(0, data.n_transitions, batch_size):
        idx = order[:, start : start + batch_size]
        obs, actions, next_obs, rewards = (t[idx] for t in train)
        loss = ensemble.nll_loss(obs, actions, next_obs, rewards, members="all")
        ensemble.optimizer.zero_grad()
        loss.backward()
        ensemble.optimizer.step()
        loss.item()


def synchronize(device: th.device) -> None:
    if device.type == "cuda":
        th.cuda.synchronize()


def per_call(fn: Callable[[], Any], calls: int, device: th.device) -> float:
    synchronize(device)
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    synchronize(device)
    return (time.perf_counter() - start) / calls


def matmul_flops(fn: Callable[[], Any], device: th.device) -> float:
    """FLOPs of the matrix products (mm, addmm, bmm, baddbmm, the GRU's) of one call of ``fn``, as torch.profiler counts."""
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with profile(activities=activities, with_flops=True) as prof:
        fn()
    return float(sum(event.flops for event in prof.key_averages()))


def matmul_peak(members: int, rows: int, inner: int, cols: int, device: th.device, seconds: float = 1.0) -> float:
    """FLOP/s of ``(members, rows, inner) @ (members, inner, cols)`` products, best of three timings of ``seconds``."""
    a, b = th.randn(members, rows, inner, device=device), th.randn(members, inner, cols, device=device)
    th.bmm(a, b)
    calls = max(int(seconds / max(per_call(lambda: th.bmm(a, b), 3, device), 1e-6)), 1)
    return 2.0 * members * rows * inner * cols / min(per_call(lambda: th.bmm(a, b), calls, device) for _ in range(3))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--sizes", choices=sorted(SIZES), default="paper", help="paper (default), cpu or quick")
    parser.add_argument("--quick", action="store_true", help="--sizes quick (kept for older commands)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    sizes = SIZES["quick" if args.quick else args.sizes]
    th.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    device = th.device(args.device)
    os.environ.setdefault("MINARI_DATASETS_PATH", str(RESULTS_DIR / ".minari_bench"))
    quick = sizes is SIZES["quick"]
    net_arch, hidden, batch, k = sizes["net_arch"], sizes["gru_hidden_size"], sizes["batch_size"], 5
    rollout_starts = sizes["rollout_batch_size"]
    sac_calls = 5 if quick else 30
    dataset_id = f"bench/hopper/synthetic{int(quick)}-v0"
    dataset = (
        minari.load_dataset(dataset_id)
        if dataset_id in minari.list_local_datasets()
        else synthetic_dataset(20 if quick else 200, 500, int(quick))
    )
    settings = dict(
        batch_size=batch, rollout_length=k, rollout_batch_size=rollout_starts,
        policy_kwargs=dict(net_arch=net_arch, gru_hidden_size=hidden), model_update_steps=sizes["model_update_steps"],
        diversity_batch_size=sizes["diversity_batch_size"],
        dynamics_kwargs=dict(net_arch=[64, 64] if quick else [200, 200, 200, 200]), seed=0, device=device,
    )  # fmt: skip
    models = {}
    for name, regularizer in (("MoDAP", "mi"), ("MAPLE-mode", None)):
        model = MoDAP("MlpGruPolicy", gym.make("Hopper-v5"), dataset=dataset, diversity_regularizer=regularizer, **settings)
        model.set_logger(configure(None, []))
        model.dynamics.set_normalizers(model.real_buffer.data)  # unfitted weights: the cost does not depend on them
        model.dynamics.set_holdout_errors(model.real_buffer.data, np.arange(1000))
        model._generate_rollouts()
        models[name] = model
    modap = models["MoDAP"]
    reference = PlainGruSac(hidden, net_arch, device)
    segments = modap.real_buffer.sample(batch)
    plain_inputs = (segments.observations, segments.actions, segments.previous_actions, segments.rewards, segments.masks)
    timings: dict[str, list[float]] = {
        key: [] for key in ("plain_sac", "modap_sac", "rollout", "mi_update", "probe", "fit_epoch", "reference_fit_epoch")
    }
    data = modap.real_buffer.data
    fit_ensemble = modap.dynamics.copy_for(OBS_DIM, ACT_DIM, device)
    fit_ensemble.max_epochs, n_fit = 1, data.n_transitions
    for _ in range(args.repeats):
        timings["plain_sac"].append(per_call(lambda: reference.update(*plain_inputs), sac_calls, device))
        timings["modap_sac"].append(per_call(lambda: modap.train(1, batch), sac_calls, device))
        starts = modap.real_buffer.sample(rollout_starts)
        timings["rollout"].append(
            per_call(lambda s=starts: model_rollout(modap.policy, modap.dynamics, s, k, modap._termination), 1, device)
        )
        timings["mi_update"].append(per_call(modap._update_dynamics, 1, device))
        timings["probe"].append(per_call(models["MAPLE-mode"]._update_dynamics, 1, device))
        # per sample of the training split: fit's epoch (with its holdout evaluations) against 0.1.0's loop
        timings["fit_epoch"].append(per_call(lambda: fit_ensemble.fit(data, seed=0), 1, device) / (0.8 * n_fit))
        timings["reference_fit_epoch"].append(per_call(lambda: reference_fit_epoch(fit_ensemble, data), 1, device) / n_fit)
    best = {key: min(values) for key, values in timings.items()}  # the least disturbed repeat on a shared machine
    # roofline: FLOPs counted once, apart from the timings (the profiler slows what it watches)
    starts = modap.real_buffer.sample(rollout_starts)
    flops = {
        "modap_sac": matmul_flops(lambda: modap.train(1, batch), device),
        "plain_sac": matmul_flops(lambda: reference.update(*plain_inputs), device),
        "rollout": matmul_flops(lambda: model_rollout(modap.policy, modap.dynamics, starts, k, modap._termination), device),
        # per training sample, as the timings
        "fit_epoch": matmul_flops(lambda: fit_ensemble.fit(data, seed=0), device) / (0.8 * n_fit),
        "reference_fit_epoch": matmul_flops(lambda: reference_fit_epoch(fit_ensemble, data), device) / n_fit,
    }
    width, dynamics_width = net_arch[0], settings["dynamics_kwargs"]["net_arch"][0]  # type: ignore[index]
    chunk = 4096 if device.type == "cpu" else rollout_starts
    peak_shapes = {
        "sac": (1, batch * (k + 1), width, width),
        "fit": (fit_ensemble.n_init_models, fit_ensemble.batch_size, dynamics_width, dynamics_width),
        "rollout": (modap.dynamics.n_models, chunk, dynamics_width, dynamics_width),
    }
    peaks = {name: matmul_peak(*shape, device) for name, shape in peak_shapes.items()}
    # the fastest each part could run if every FLOP ran at its peak and nothing else took time
    fastest = {
        "sac": peaks["sac"] / flops["modap_sac"],
        "fit": peaks["fit"] / flops["fit_epoch"],
        "rollout": peaks["rollout"] / (flops["rollout"] / (rollout_starts * k)),
    }
    freq = modap.rollout_freq
    iteration = {
        "MoDAP": freq * best["modap_sac"] + best["rollout"] + best["mi_update"],
        "MAPLE-mode": freq * best["modap_sac"] + best["rollout"] + best["probe"],
    }
    results = {
        "device": str(device), "quick": quick, "threads": th.get_num_threads(), "load_average": os.getloadavg(),
        "sizes": dict(net_arch=net_arch, gru_hidden_size=hidden, batch_size=batch, rollout_length=k,
                      rollout_batch_size=rollout_starts, rollout_freq=freq, model_update_steps=modap.model_update_steps,
                      diversity_batch_size=modap.diversity_batch_size),
        "seconds": best, "all_seconds": timings, "iteration_seconds": iteration,
        "matmul_flops": flops, "peak_flops_per_s": peaks, "peak_shapes": peak_shapes, "fastest_possible": fastest,
    }  # fmt: skip
    sac_ratio = best["plain_sac"] / best["modap_sac"]
    lines = [
        f"Device {device}, {th.get_num_threads()} thread(s), load average {os.getloadavg()[0]:.2f}; best of "
        f"{args.repeats} repeats; sizes {results['sizes']}.",
        "",
        "| part | MoDAP | reference | ratio |",
        "| --- | ---: | ---: | ---: |",
        f"| SAC update (updates/s) | {1 / best['modap_sac']:.1f} | {1 / best['plain_sac']:.1f} (plain torch) "
        f"| {sac_ratio:.2f}x |",
        f"| rollouts (transitions/s, {rollout_starts} starts x {k}) | {rollout_starts * k / best['rollout']:,.0f} | | |",
        f"| model update per iteration (s) | {best['mi_update']:.2f} (MI) | {best['probe']:.2f} (MAPLE-mode probe) | |",
        f"| MI update share of an iteration | {best['mi_update'] / iteration['MoDAP']:.1%} | | |",
        f"| end to end (updates/s) | {freq / iteration['MoDAP']:.1f} | {freq / iteration['MAPLE-mode']:.1f} (MAPLE-mode) | "
        f"{iteration['MAPLE-mode'] / iteration['MoDAP']:.2f}x |",
        f"| ensemble training (samples/s, one fit epoch) | {1 / best['fit_epoch']:,.0f} | "
        f"{1 / best['reference_fit_epoch']:,.0f} (0.1.0's epoch loop) "
        f"| {best['reference_fit_epoch'] / best['fit_epoch']:.2f}x |",
        f"| 1M updates (hours) | {1e6 / freq * iteration['MoDAP'] / 3600:.1f} | "
        f"{1e6 / freq * iteration['MAPLE-mode'] / 3600:.1f} | |",
    ]
    rollout_rate = rollout_starts * k / best["rollout"]

    def shape(name: str) -> str:
        members, rows, inner, cols = peak_shapes[name]
        return f"{members} x ({rows}x{inner} @ {inner}x{cols})"

    def row(label: str, name: str, peak: str, seconds: float, bound: str = "", target: str = "") -> str:
        achieved = flops[name] / seconds
        return (
            f"| {label} | {flops[name] / 1e9:.4g} | {achieved / 1e9:.1f} | {peaks[peak] / 1e9:.1f} ({shape(peak)}) | "
            f"{achieved / peaks[peak]:.0%} | {bound} | {target} |"
        )

    lines += [
        "",
        "Roofline: matrix-product FLOPs of each call (torch.profiler's count) against the FLOP/s of one large product of",
        "the part's main shape, timed in this run. *Fastest possible*: every FLOP at that peak and nothing else taking",
        "time, a bound on any implementation of the same computation.",
        "",
        "| part | matmul GFLOP per call | achieved GFLOP/s | peak GFLOP/s (shape) | share of peak | "
        "fastest possible, and its ratio to the reference | target |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
        row("SAC update, MoDAP", "modap_sac", "sac", best["modap_sac"],
            bound=f"{fastest['sac']:.1f} updates/s: {fastest['sac'] * best['plain_sac']:.2f}x the plain update",
            target="1.5x"),
        row("SAC update, plain torch", "plain_sac", "sac", best["plain_sac"]),
        row("ensemble training, per sample (`fit` epoch)", "fit_epoch", "fit", best["fit_epoch"],
            bound=f"{fastest['fit']:,.0f} samples/s: {fastest['fit'] * best['reference_fit_epoch']:.2f}x 0.1.0's loop",
            target="1.5x"),
        row("ensemble training, per sample (0.1.0's loop)", "reference_fit_epoch", "fit", best["reference_fit_epoch"]),
        row(f"rollouts, {rollout_starts} starts x {k}", "rollout", "rollout", best["rollout"],
            bound=f"{fastest['rollout']:,.0f} transitions/s: {fastest['rollout'] / rollout_rate:.2f}x today's",
            target="2x"),
    ]  # fmt: skip
    table = "\n".join(lines) + "\n"
    print(table)
    suffix = "" if args.sizes == "paper" and not quick else f"_{'quick' if quick else args.sizes}"
    suffix += "_cuda" if device.type == "cuda" else ""
    RESULTS_DIR.mkdir(exist_ok=True)
    (RESULTS_DIR / f"throughput{suffix}.md").write_text(table)
    (RESULTS_DIR / f"throughput{suffix}.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
