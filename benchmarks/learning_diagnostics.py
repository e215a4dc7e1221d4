"""Learning diagnostics: why MAPLE-mode (frozen models) does not learn Hopper (``results/learning_diagnostics/``).

Sub-commands (run each with ``OMP_NUM_THREADS=1``):

``pretrain``  train one ensemble on the dataset and save it (shared by every run)::

    python benchmarks/learning_diagnostics.py pretrain --dataset local/hopper/medium-v0 --env Hopper-v5 \
        --ensemble logs/diag/hopper_ensemble.pt --max-epochs 40

``train``  MAPLE-mode training at reduced sizes with periodic diagnostics; ``--rollouts sim`` replaces the ensemble
by MuJoCo (k-step rollouts from dataset states in the true simulator, rewards and terminations of the real env) as
MoDAP's ``rollout_source``: the rest of the training is the package's, unchanged::

    python benchmarks/learning_diagnostics.py train --rollouts model --steps 20000 --out logs/diag/model.json
    python benchmarks/learning_diagnostics.py train --rollouts sim --steps 20000 --out logs/diag/sim.json

At every ``--eval-freq`` steps it records:

- ``eval``: deterministic returns, normalised scores and episode lengths in the real env (``--eval-episodes``);
- ``q_real``: Q(s, a_data, z) of the critics on dataset states vs the data's Monte-Carlo discounted return;
  ``q_eval``: Q(s_0, pi(s_0)) at the evaluation episodes' first states vs their actual discounted return;
- ``replay``: model rollouts of the current policy (as in training) replayed in MuJoCo from the same start states
  with the same actions: mean reward per step (model vs real env), termination rates, state errors.

``falls``  the elites near falls: dataset transitions that end in a termination within a few steps, the elites'
predictions there and whether the termination rule fires on them.

``policy-states``  where a trained policy goes: its deterministic episodes in the real env, scored along the way by
its own ensemble (``model.dynamics.predict``): MAPLE's penalty (the largest elite std norm of the next state), the
elites' disagreement (std across elites of the mean next state, as a norm) and the elites' reward and next-state
errors against the real env, early in the episode and over its last steps, beside the same numbers on the data::

    python benchmarks/learning_diagnostics.py policy-states --model JOB/model.zip --env Hopper-v5 \
        --dataset local/hopper/medium-v0 --out logs/diag/states.json

``pose``  one observation dimension (``--obs-index``, e.g. HalfCheetah's body pitch, 1) on the data and along a
trained policy's deterministic episodes: its mean and the fraction beyond ``--threshold`` in absolute value (pitch
beyond pi/2: the body upside down), with the squared action norm and ``--velocity-index`` (the forward velocity);
for the data also how many episodes never go beyond it, and the first step at which the others do::

    python benchmarks/learning_diagnostics.py pose --model JOB/model.zip --env HalfCheetah-v5 \
        --dataset local/halfcheetah/medium-v0 --obs-index 1 --threshold 1.5708 --velocity-index 8 --out pose.json

``critic``  a trained policy's critics: Q(s, a_data) on ``--replay-starts`` dataset transitions against the data's
Monte-Carlo discounted return, Q(s_0, pi(s_0)) at the env's start against the actual discounted return of
``--eval-episodes`` deterministic episodes (with their lengths and how they ended), and the entropy coefficient::

    python benchmarks/learning_diagnostics.py critic --model JOB/model.zip --env Walker2d-v5 \
        --dataset local/walker2d/medium-v0 --replay-starts 2000 --eval-episodes 2 --out critic.json

``replay``  check b on a trained policy: its model rollouts from dataset states, ``--replay-lengths`` steps long,
replayed in MuJoCo with the same actions from the same starts (reward per step, falls the models miss)::

    python benchmarks/learning_diagnostics.py replay --model JOB/model.zip --env Walker2d-v5 \
        --dataset local/walker2d/medium-v0 --replay-lengths 5 50 --out logs/diag/replay.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

from sb3_modap import MoDAP
from sb3_modap.common.data import OfflineData, load_offline_data
from sb3_modap.common.dynamics import DynamicsEnsemble
from sb3_modap.common.recurrent.policies import MlpGruPolicy
from sb3_modap.common.rollout import model_rollout
from sb3_modap.common.termination import TerminationFn, get_termination_fn
from sb3_modap.common.type_aliases import SegmentSamples
from sb3_modap.modap.diagnostics import real_value_check


# ----------------------------------------------------------------------------- the true simulator
class MujocoStepper:
    """Steps a Gymnasium MuJoCo env from arbitrary observations (positions but x, then velocities)."""

    def __init__(self, env_id: str):
        self.env = gym.make(env_id)
        self.env.reset(seed=0)
        self.u = self.env.unwrapped
        self.nq, self.nv = self.u.model.nq, self.u.model.nv

    def state_from_obs(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = len(obs)
        qpos = np.zeros((n, self.nq))
        qpos[:, 1:] = obs[:, : self.nq - 1]
        qvel = np.array(obs[:, self.nq - 1 : self.nq - 1 + self.nv], dtype=np.float64)
        return qpos, qvel

    def step(self, qpos: np.ndarray, qvel: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        """One env step from (qpos, qvel) (updated in place); returns obs, reward, terminated."""
        self.u.set_state(qpos, qvel)
        obs, reward, terminated, _, _ = self.u.step(action)
        qpos[:] = self.u.data.qpos
        qvel[:] = self.u.data.qvel
        return obs, float(reward), bool(terminated)


@th.no_grad()
def sim_rollout(
    policy: Any, stepper: MujocoStepper, start: SegmentSamples, k: int, actions: th.Tensor | None = None
) -> tuple[SegmentSamples, dict[str, float]]:
    """
    The same k-step segments as ``model_rollout``, but in MuJoCo: the policy acts (unless ``actions``, scaled, are
    given: then they are replayed), the env gives next states, rewards and terminations.
    """
    obs = start.observations[:, 0].clone()
    n = len(obs)
    qpos, qvel = stepper.state_from_obs(obs.numpy().astype(np.float64))
    previous, hidden = start.previous_actions, start.actor_hidden
    alive = np.ones(n, dtype=bool)
    observations, acts, rewards, terminations, masks = [obs], [], [], [], []
    for t in range(k):
        if actions is None:
            action, hidden = policy.actor.step(obs, previous, hidden)
        else:
            action = actions[:, t]
        env_action = policy.unscale_action_tensor(action).numpy().astype(np.float64)
        next_obs = obs.clone().numpy()
        reward = np.zeros(n, dtype=np.float32)
        term = np.zeros(n, dtype=np.float32)
        for i in np.flatnonzero(alive):
            o, r, d = stepper.step(qpos[i], qvel[i], env_action[i])
            next_obs[i], reward[i], term[i] = o, r, d
        masks.append(th.as_tensor(alive.astype(np.float32)))
        alive = alive & (term == 0)
        obs = th.as_tensor(next_obs, dtype=th.float32)
        observations.append(obs)
        acts.append(action)
        rewards.append(th.as_tensor(reward))
        terminations.append(th.as_tensor(term))
        previous = action
    seg = SegmentSamples(
        observations=th.stack(observations, 1),
        actions=th.stack(acts, 1),
        previous_actions=start.previous_actions,
        rewards=th.stack(rewards, 1),
        terminations=th.stack(terminations, 1),
        masks=th.stack(masks, 1),
        actor_hidden=start.actor_hidden,
        critic_hidden=start.critic_hidden,
    )
    valid = seg.masks.sum()
    stats = {
        "reward_mean": float((seg.rewards * seg.masks).sum() / valid),
        "termination_rate": float(seg.terminations.sum() / valid),
    }
    return seg, stats


class SimulatorRollouts:
    """
    MoDAP's ``rollout_source`` in the true simulator (a diagnostic): the same k-step segments from the same dataset
    starts, stepped by MuJoCo instead of the elites.

    :param env_id: the MuJoCo env the dataset was recorded on
    :param policy_start_fraction: the share of starts replaced by states the current (stochastic) policy visits in the
        real env, with their GRU states (a control, not offline RL)
    """

    def __init__(self, env_id: str, policy_start_fraction: float = 0.0):
        self.env_id, self.policy_start_fraction = env_id, policy_start_fraction
        self.stepper = MujocoStepper(env_id)
        self._own_env: gym.Env | None = None
        self._own_seed = 50_000

    def rollout(self, policy: MlpGruPolicy, starts: SegmentSamples) -> tuple[SegmentSamples, dict[str, float]]:
        k, n = starts.actions.shape[1], len(starts.previous_actions)
        n_own = round(self.policy_start_fraction * n)
        stats: dict[str, float] = {}
        if n_own > 0:
            own = self._own_states(policy, n_own, k)
            starts = SegmentSamples(*(th.cat([field[: n - n_own], extra]) for field, extra in zip(starts, own)))
            stats["own_states"] = float(n_own)
        segments, sim_stats = sim_rollout(policy, self.stepper, starts, k)
        return segments, {**sim_stats, **stats}

    @th.no_grad()
    def _own_states(self, policy: MlpGruPolicy, n: int, k: int) -> SegmentSamples:
        """``n`` states visited by the current (stochastic) policy in the real env, with their GRU states."""
        if self._own_env is None:
            self._own_env = gym.make(self.env_id)
        env, hs = self._own_env, policy.gru_hidden_size
        rec: dict[str, list[th.Tensor]] = {"obs": [], "prev": [], "ha": [], "hc": []}
        while len(rec["obs"]) < n:
            o, _ = env.reset(seed=self._own_seed)
            self._own_seed += 1
            ha, hc = th.zeros(1, hs), th.zeros(1, hs)
            prev = th.zeros(1, policy.action_dim)
            done = False
            while not done and len(rec["obs"]) < n:
                ot = th.as_tensor(o, dtype=th.float32)[None]
                rec["obs"].append(ot[0])
                rec["prev"].append(prev[0])
                rec["ha"].append(ha[0])
                rec["hc"].append(hc[0])
                a, ha = policy.actor.step(ot, prev, ha)
                hc = policy.critic.encoder.step(ot, prev, hc)
                o, _, term, trunc, _ = env.step(policy.unscale_action_tensor(a)[0].numpy())
                prev = a
                done = term or trunc
        obs = th.stack(rec["obs"])
        m = len(obs)
        return SegmentSamples(
            observations=obs.unsqueeze(1).repeat(1, k + 1, 1),
            actions=th.zeros(m, k, policy.action_dim),
            previous_actions=th.stack(rec["prev"]),
            rewards=th.zeros(m, k),
            terminations=th.zeros(m, k),
            masks=th.ones(m, k),
            actor_hidden=th.stack(rec["ha"]),
            critic_hidden=th.stack(rec["hc"]),
        )


def exact_returns(data: OfflineData | None) -> np.ndarray:
    """Whether each transition's Monte-Carlo return is its value: its episode terminated, or the truncated tail is
    beyond 400 steps (gamma^400 < 2%)."""
    assert data is not None, "the model's dataset is attached (set_dataset) before its returns are read"
    exact = np.zeros(data.n_transitions, dtype=bool)
    for start, length in zip(data.episode_starts, data.episode_lengths):
        terminated = bool(data.terminations[start + length - 1])
        exact[start : start + length] = terminated | (length - np.arange(length) > 400)
    return exact


def q_on_real(model: MoDAP, idx: np.ndarray, returns_to_go: th.Tensor) -> dict[str, float]:
    """The package's :func:`real_value_check` on the given dataset transitions, with the actor's action's Q too."""
    check = real_value_check(model.critic, model.real_buffer, returns_to_go, starts=th.as_tensor(idx), actor=model.actor)
    return {
        "q_data_mean": check["q_real"],
        "q_pi_mean": check["q_pi_real"],
        "mc_data_mean": check["mc_return_real"],
        "q_data_minus_mc": check["q_overestimation"],
    }


def termination_of(model: MoDAP) -> TerminationFn:
    """The termination rule the model's rollouts use (its env's, or the one it was given)."""
    return get_termination_fn(model.env_spec or model.env_id, model.termination_fn)


def evaluate(model: MoDAP, env_id: str, n_episodes: int, seed: int) -> dict[str, Any]:
    env = gym.make(env_id)
    gamma = model.gamma
    returns, lengths, q0, g0, causes = [], [], [], [], []
    for ep in range(n_episodes):
        obs, _ = env.reset(seed=seed + ep)
        state, start = None, np.ones(1, dtype=bool)
        total, disc, t, done = 0.0, 0.0, 0, False
        first_q = None
        while not done:
            if first_q is None:
                with th.no_grad():
                    o = th.as_tensor(obs, dtype=th.float32)[None]
                    zeros_h = th.zeros(1, model.policy.gru_hidden_size)
                    zeros_a = th.zeros(1, model.policy.action_dim)
                    za = model.actor.encoder.step(o, zeros_a, zeros_h)
                    a = model.actor.act(o, za, deterministic=True)
                    zc = model.critic.encoder.step(o, zeros_a, zeros_h)
                    first_q = float(model.critic(o, zc, a).min(0).values)
            action, state = model.predict(obs, state=state, episode_start=start, deterministic=True)
            start = np.zeros(1, dtype=bool)
            obs, r, term, trunc, _ = env.step(action)
            total += r
            disc += gamma**t * r
            t += 1
            done = term or trunc
        returns.append(total)
        lengths.append(t)
        if term:  # which health condition ended it (Hopper/Walker2d: obs[0] height, obs[1] angle)
            causes.append(f"z={obs[0]:.2f},angle={obs[1]:.2f}")
        else:
            causes.append("truncated")
        q0.append(first_q)
        g0.append(disc)
    returns = np.array(returns)
    return {
        "returns": returns.round(1).tolist(),
        "mean_return": float(returns.mean()),
        "normalized": float(model.normalized_score(returns.mean())),
        "lengths": lengths,
        "end_states": causes,
        "q_start_mean": float(np.mean(q0)),
        "discounted_return_mean": float(np.mean(g0)),
    }


@th.no_grad()
def replay_check(model: MoDAP, stepper: MujocoStepper, n: int) -> dict[str, float]:
    """Model rollouts of the current policy, replayed in MuJoCo with the same actions from the same starts."""
    model.policy.set_training_mode(False)
    start = model.real_buffer.sample(n)
    seg, _ = model_rollout(
        model.policy,
        model.dynamics,
        start,
        model.rollout_length,
        termination_of(model),
        obs_clip_margin=model.obs_clip_margin,
        uncertainty_penalty=model.uncertainty_penalty,
    )
    sim, _ = sim_rollout(model.policy, stepper, start, model.rollout_length, actions=seg.actions)
    # steps valid in both (the real env may have terminated earlier)
    both = seg.masks * sim.masks
    nb = both.sum()
    step_err = (seg.observations[:, 1:] - sim.observations[:, 1:]).abs()  # (n, k, obs)
    # per step: state error of the first step only (same start, same action)
    first_err = step_err[:, 0].mean(-1)
    out = {
        "model_reward_mean": float((seg.rewards * both).sum() / nb),
        "real_reward_mean": float((sim.rewards * both).sum() / nb),
        "model_termination_rate": float(seg.terminations.sum() / seg.masks.sum()),
        "real_termination_rate": float(sim.terminations.sum() / sim.masks.sum()),
        # segments the real env ends but the model does not
        "real_terminated_segments": float(sim.terminations.sum(1).clamp(max=1).mean()),
        "model_terminated_segments": float(seg.terminations.sum(1).clamp(max=1).mean()),
        "missed_terminations": float(((sim.terminations.sum(1) > 0) & (seg.terminations.sum(1) == 0)).float().mean()),
        "first_step_abs_err": float(first_err.mean()),
        "last_step_abs_err": float((step_err[:, -1].mean(-1) * both[:, -1]).sum() / both[:, -1].sum().clamp_min(1)),
        "model_return_k": float((seg.rewards * seg.masks).sum(1).mean()),
        "real_return_k": float((sim.rewards * sim.masks).sum(1).mean()),
    }
    # reward gap on the first step (pure one-step error, same state and action)
    out["first_step_reward_gap"] = float((seg.rewards[:, 0] - sim.rewards[:, 0]).mean())
    return out


# ----------------------------------------------------------------------------- commands
def make_model(args: argparse.Namespace, env: gym.Env, **overrides: Any) -> MoDAP:
    kwargs: dict[str, Any] = dict(
        n_models=5,
        n_init_models=7,
        rollout_length=args.rollout_length,
        rollout_batch_size=args.rollout_batch_size,
        rollout_freq=args.rollout_freq,
        real_ratio=args.real_ratio,
        actor_bc_coef=args.actor_bc_coef,
        actor_average_tau=0.0,  # the recorded diagnostics act with the trained actor
        batch_size=args.batch_size,
        diversity_regularizer=None if args.regularizer == "none" else args.regularizer,
        uncertainty_penalty=args.uncertainty_penalty,
        policy_kwargs=dict(net_arch=args.net_arch, gru_hidden_size=args.gru_hidden_size),
        dynamics=args.ensemble,
        diversity_batch_size=256,
        model_update_steps=20,
        seed=args.seed,
        device="cpu",
    )
    if args.gamma is not None:
        kwargs["gamma"] = args.gamma
    if args.lib_horizon is not None:  # the package's own MoDAP(rollout_horizon=...)
        kwargs["rollout_horizon"] = args.lib_horizon
    return MoDAP("MlpGruPolicy", env, dataset=args.dataset, **{**kwargs, **overrides})


def cmd_pretrain(args: argparse.Namespace) -> None:
    env = gym.make(args.env)
    model = MoDAP(
        "MlpGruPolicy",
        env,
        dataset=args.dataset,
        diversity_regularizer=None,
        dynamics_kwargs=dict(max_epochs=args.max_epochs),
        policy_kwargs=dict(net_arch=[128, 128], gru_hidden_size=64),
        seed=0,
        device="cpu",
        verbose=1,
    )
    t0 = time.time()
    summary = model.pretrain_dynamics()
    os.makedirs(os.path.dirname(os.path.abspath(args.ensemble)), exist_ok=True)
    model.dynamics.save(args.ensemble)
    print(
        f"ensemble: {summary['epochs']} epochs in {time.time() - t0:.0f} s; holdout mse {summary['holdout_mse'].round(4)};"
        f" elites {summary['elite_indices'].tolist()}; saved to {args.ensemble}"
    )


def cmd_train(args: argparse.Namespace) -> None:
    from stable_baselines3.common.logger import configure

    th.manual_seed(args.seed)
    env = gym.make(args.env)
    if args.rollout_horizon is not None:  # the package's MoDAP(rollout_horizon=...): long model rollouts in segments
        args.lib_horizon = args.rollout_horizon
    if args.rollouts == "sim":
        # the simulator as the rollout source; the models are not used, so neither updated nor probed
        source = SimulatorRollouts(args.env, args.policy_start_fraction)
        model = make_model(args, env, rollout_source=source, diversity_regularizer=None, diversity_probe=False)
    else:
        model = make_model(args, env)
    log_dir = os.path.splitext(args.out)[0] + "_logs"
    model.set_logger(configure(log_dir, ["csv", "stdout"] if args.verbose else ["csv"]))
    stepper = MujocoStepper(args.env)
    mc, exact = model.real_buffer.returns_to_go(model.gamma), exact_returns(model.offline_data)
    rng = np.random.default_rng(123)
    probe = rng.choice(np.flatnonzero(exact), size=min(2000, int(exact.sum())), replace=False)
    record: dict[str, Any] = {"args": vars(args), "points": []}
    t0 = time.time()
    done = 0

    def point() -> None:
        p: dict[str, Any] = {"steps": done, "wall_s": round(time.time() - t0, 1)}
        p["eval"] = evaluate(model, args.env, args.eval_episodes, seed=10_000)
        p["q_real"] = q_on_real(model, probe, mc)
        if args.rollouts == "model" and done > 0:
            p["replay"] = replay_check(model, stepper, args.replay_starts)
        record["points"].append(p)
        e, q = p["eval"], p["q_real"]
        line = (
            f"[{done:6d} steps, {p['wall_s']:6.0f} s] score {e['normalized']:6.1f} return {e['mean_return']:7.1f} "
            f"len {e['lengths']} end {e['end_states'][:2]} | "
            f"Q(s0,pi) {e['q_start_mean']:6.1f} vs G0 {e['discounted_return_mean']:6.1f} | "
            f"Q(s,a_data) {q['q_data_mean']:6.1f} vs MC {q['mc_data_mean']:6.1f}"
        )
        if "replay" in p:
            r = p["replay"]
            line += (
                f" | replay r model {r['model_reward_mean']:.2f} real {r['real_reward_mean']:.2f}, term model "
                f"{r['model_terminated_segments']:.3f} real {r['real_terminated_segments']:.3f}"
            )
        print(line, flush=True)
        with open(args.out, "w") as f:
            json.dump(record, f, indent=1)

    while done < args.steps:
        chunk = min(args.eval_freq, args.steps - done)
        model.learn(chunk, reset_num_timesteps=done == 0, log_interval=1000)
        done += chunk
        point()
    if args.save_policy:
        model.save(args.save_policy)


@th.no_grad()
def cmd_falls(args: argparse.Namespace) -> None:
    """Elites on the dataset's last transitions before a termination."""
    env = gym.make(args.env)
    model = make_model(args, env)
    data = model.offline_data
    dyn: DynamicsEnsemble = model.dynamics
    term_fn = termination_of(model)
    ends = [data.episode_starts[e] + data.episode_lengths[e] - 1 for e in range(data.n_episodes)]
    ends = np.array([i for i in ends if data.terminations[i]])
    out: dict[str, Any] = {"n_terminating_episodes": len(ends), "n_episodes": int(data.n_episodes)}
    width = dyn.obs_high - dyn.obs_low
    low, high = dyn.obs_low - model.obs_clip_margin * width, dyn.obs_high + model.obs_clip_margin * width
    out["clip_range_z"] = [float(low[0]), float(high[0])]
    out["clip_range_angle"] = [float(low[1]), float(high[1])]
    out["data_range_z"] = [float(dyn.obs_low[0]), float(dyn.obs_high[0])]
    out["data_range_angle"] = [float(dyn.obs_low[1]), float(dyn.obs_high[1])]
    # one step: at the terminal transition, with the data's action, does the rule fire on each elite's mean / sample?
    obs = th.as_tensor(data.observations[ends])
    act = th.as_tensor(data.actions[ends])
    nxt = th.as_tensor(data.next_observations[ends])
    out["rule_on_true_next"] = float(term_fn(obs, act, nxt).float().mean())
    mean, _logstd = dyn.forward_normalized(obs, act)
    pred_next, _pred_r = dyn.denormalize_target(obs, mean)
    pred_next = pred_next.clamp(low, high)
    fires = term_fn(obs, act, pred_next).float()  # (n_models, n)
    out["rule_on_elite_mean_next"] = fires.mean(1).tolist()
    out["one_step_abs_err_terminal"] = float((pred_next - nxt).abs().mean())
    # which condition ends real episodes
    out["true_next_z_mean"] = float(nxt[:, 0].mean())
    out["true_next_angle_abs_mean"] = float(nxt[:, 1].abs().mean())
    out["true_cause_angle"] = float((nxt[:, 1].abs() >= 0.2).float().mean())
    out["true_cause_z"] = float((nxt[:, 0] <= 0.7).float().mean())
    out["true_cause_state"] = float(((nxt[:, 1:].abs() >= 100).any(-1)).float().mean())
    # multi-step open loop from h steps before the termination, data actions replayed in each elite (mean prediction)
    for h in (2, 3, 5, 10):
        starts = ends - (h - 1)
        ok = data.step_index[ends] >= h - 1
        starts = starts[ok]
        o = th.as_tensor(data.observations[starts]).unsqueeze(0).repeat(dyn.n_models, 1, 1)
        fired = th.zeros(dyn.n_models, len(starts), dtype=th.bool)
        for t in range(h):
            a = th.as_tensor(data.actions[starts + t]).unsqueeze(0).repeat(dyn.n_models, 1, 1)
            m, _ = dyn.forward_normalized(o, a)
            o2, _ = dyn.denormalize_target(o, m)
            o2 = o2.clamp(low, high)
            fired |= term_fn(o, a, o2)
            o = o2
        out[f"open_loop_{h}_steps_fired_within"] = fired.float().mean(1).tolist()
        # with the rollout's sampled noise too
    print(json.dumps(out, indent=1))
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)


def _uncertainty(dyn: DynamicsEnsemble, obs: np.ndarray, actions: np.ndarray) -> dict[str, np.ndarray]:
    """MAPLE's penalty and the elites' disagreement at each (obs, action), and the elites' mean predictions."""
    mean, std = dyn.predict(obs.astype(np.float32), actions.astype(np.float32))
    return {
        "penalty": np.linalg.norm(std[..., :-1], axis=-1).max(0),
        "disagreement": np.linalg.norm(mean[..., :-1].std(0), axis=-1),
        "mean": mean,
    }


def cmd_policy_states(args: argparse.Namespace) -> None:
    """A trained policy's real-env states, scored by its ensemble, beside the data's."""
    model = MoDAP.load(args.model, device="cpu")
    dyn = model.dynamics
    data = load_offline_data(args.dataset)
    rng = np.random.default_rng(args.seed)
    idx = rng.choice(len(data.observations), min(5000, len(data.observations)), replace=False)
    actions = data.actions[idx]  # the env's units, as predict takes them
    on_data = _uncertainty(dyn, data.observations[idx], actions)
    uniform = rng.uniform(model.action_space.low, model.action_space.high, actions.shape)
    on_uniform = _uncertainty(dyn, data.observations[idx], uniform)
    out: dict[str, Any] = {
        "model": args.model,
        "data": {key: float(on_data[key].mean()) for key in ("penalty", "disagreement")},
        "data_states_uniform_actions": {key: float(on_uniform[key].mean()) for key in ("penalty", "disagreement")},
        "episodes": [],
    }
    env = gym.make(args.env)
    last = args.last_steps
    for episode in range(args.eval_episodes):
        obs, _ = env.reset(seed=10000 + episode)
        state, start, done = None, np.ones(1, dtype=bool), False
        observations, taken, rewards, next_observations = [], [], [], []
        terminated = False
        while not done:
            action, state = model.predict(obs[None], state=state, episode_start=start, deterministic=True)
            start[:] = False
            observations.append(obs)
            taken.append(action[0])
            obs, reward, terminated, truncated, _ = env.step(action[0])
            rewards.append(reward)
            next_observations.append(obs)
            done = terminated or truncated
        scored = _uncertainty(dyn, np.array(observations), np.array(taken))
        reward_error = np.abs(scored["mean"][..., -1] - np.array(rewards)).mean(0)
        state_error = np.abs(scored["mean"][..., :-1] - np.array(next_observations)).mean((0, 2))
        # disjoint parts: an episode no longer than --last-steps has no early part
        parts = {f"last_{last}": slice(-last, None)}
        if len(rewards) > last:
            parts["early"] = slice(0, len(rewards) - last)
        out["episodes"].append(
            {"length": len(rewards), "terminated": bool(terminated), "return": float(np.sum(rewards)),
             "reward_per_step": float(np.mean(rewards)),
             **{f"{name}_{key}": float(values[part].mean()) for name, part in parts.items()
                for key, values in (("penalty", scored["penalty"]), ("disagreement", scored["disagreement"]),
                                    ("reward_abs_err", reward_error), ("next_obs_abs_err", state_error))}}
        )  # fmt: skip
    print(json.dumps(out, indent=1))
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)


def pose_summary(observations: np.ndarray, actions: np.ndarray, args: argparse.Namespace) -> dict[str, float]:
    """Mean of ``--obs-index``, its share beyond ``--threshold`` in absolute value, the actions and the velocity."""
    value = observations[:, args.obs_index]
    return {
        "mean": float(value.mean()),
        "beyond_threshold": float((np.abs(value) > args.threshold).mean()),
        "action_sq_norm": float((actions**2).sum(-1).mean()),
        "velocity_mean": float(observations[:, args.velocity_index].mean()),
    }


def cmd_pose(args: argparse.Namespace) -> None:
    model = MoDAP.load(args.model, device="cpu")
    data = load_offline_data(args.dataset)
    out: dict[str, Any] = {"model": args.model, "obs_index": args.obs_index, "threshold": args.threshold}
    out["data"] = pose_summary(data.observations, data.actions, args)
    # the step at which each episode of the data first goes beyond the threshold (-1: never)
    first = []
    for start, length in zip(data.episode_starts, data.episode_lengths):
        beyond = np.abs(data.observations[start : start + length, args.obs_index]) > args.threshold
        first.append(int(np.argmax(beyond)) if beyond.any() else -1)
    crossed = [step for step in first if step >= 0]
    out["data"]["episodes"] = len(first)
    out["data"]["episodes_never_beyond"] = len(first) - len(crossed)
    if crossed:
        out["data"]["first_step_beyond"] = {
            "min": int(min(crossed)),
            "median": float(np.median(crossed)),
            "max": int(max(crossed)),
        }
    env = gym.make(args.env)
    episodes = []
    for episode in range(args.eval_episodes):
        obs, _ = env.reset(seed=10_000 + episode)
        state, start, done = None, np.ones(1, dtype=bool), False
        observations, actions = [], []
        while not done:
            action, state = model.predict(obs, state=state, episode_start=start, deterministic=True)
            start = np.zeros(1, dtype=bool)
            obs, _, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            actions.append(np.asarray(action, dtype=np.float64))
            done = terminated or truncated
        episodes.append(pose_summary(np.array(observations), np.array(actions), args))
    out["policy"] = {key: float(np.mean([e[key] for e in episodes])) for key in episodes[0]}
    out["policy_episodes"] = episodes
    print(json.dumps({k: out[k] for k in ("data", "policy")}, indent=1))
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)


def cmd_replay(args: argparse.Namespace) -> None:
    """:func:`replay_check` on a trained model, at each of ``--replay-lengths``."""
    th.manual_seed(args.seed)
    model = MoDAP.load(args.model, device="cpu", dataset=args.dataset)
    stepper = MujocoStepper(args.env)
    out: dict[str, Any] = {"model": args.model, "starts": args.replay_starts}
    for length in args.replay_lengths:
        model.rollout_length = length  # one segment of this length per start
        out[f"length_{length}"] = replay_check(model, stepper, args.replay_starts)
    print(json.dumps(out, indent=1))
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)


def cmd_critic(args: argparse.Namespace) -> None:
    """A trained policy's critics against the returns they estimate, on the data and at the env's start."""
    th.manual_seed(args.seed)
    model = MoDAP.load(args.model, device="cpu", dataset=args.dataset)
    model.set_dataset(args.dataset)  # offline_data for the Monte-Carlo returns
    returns, exact = model.real_buffer.returns_to_go(model.gamma), exact_returns(model.offline_data)
    exact_idx = np.flatnonzero(exact)
    idx = np.random.default_rng(args.seed).choice(exact_idx, min(args.replay_starts, len(exact_idx)), replace=False)
    with th.no_grad():
        out: dict[str, Any] = {"model": args.model, "transitions": len(idx), **q_on_real(model, idx, returns)}
    out["ent_coef"] = float(model.ent_coef_tensor if model.log_ent_coef is None else th.exp(model.log_ent_coef.detach()))
    out["episodes"] = evaluate(model, args.env, args.eval_episodes, args.seed)
    print(json.dumps(out, indent=1))
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("command", choices=["pretrain", "train", "falls", "policy-states", "replay", "pose", "critic"])
    parser.add_argument("--model", default=None, help="policy-states: a trained MoDAP zip")
    parser.add_argument("--replay-lengths", type=int, nargs="+", default=[5, 50], help="replay: rollout lengths")
    parser.add_argument("--last-steps", type=int, default=20, help="policy-states: the episodes' last steps scored apart")
    parser.add_argument("--dataset", default="local/hopper/medium-v0")
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--ensemble", default="logs/diag/hopper_ensemble.pt")
    parser.add_argument("--max-epochs", type=int, default=40)
    parser.add_argument("--rollouts", choices=["model", "sim"], default="model")
    parser.add_argument("--regularizer", default="none")
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--eval-freq", type=int, default=2500)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--replay-starts", type=int, default=2000)
    parser.add_argument("--rollout-length", type=int, default=5)
    parser.add_argument(
        "--rollout-horizon",
        type=int,
        default=None,
        help="model rollouts of this many steps (a multiple of k) cut into k-step segments (MoDAP(rollout_horizon=...))",
    )
    parser.add_argument("--lib-horizon", type=int, default=None, help="MoDAP(rollout_horizon=...) of the package")
    parser.add_argument("--rollout-batch-size", type=int, default=10000)
    parser.add_argument("--rollout-freq", type=int, default=1000)
    parser.add_argument(
        "--policy-start-fraction",
        type=float,
        default=0.0,
        help="--rollouts sim: fraction of rollout starts from states the current policy visits (a control)",
    )
    parser.add_argument("--real-ratio", type=float, default=0.05)
    parser.add_argument("--actor-bc-coef", type=float, default=0.0, help="the recorded diagnostics: 0 (no BC term)")
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--uncertainty-penalty", type=float, default=0.0)
    parser.add_argument("--gamma", type=float, default=None)
    parser.add_argument("--net-arch", type=int, nargs="+", default=[128, 128])
    parser.add_argument("--gru-hidden-size", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="logs/diag/run.json")
    parser.add_argument("--save-policy", default=None)
    parser.add_argument("--verbose", action="store_true")
    parser.add_argument("--obs-index", type=int, default=1, help="pose: the observation dimension (HalfCheetah's pitch)")
    parser.add_argument("--threshold", type=float, default=np.pi / 2, help="pose: the |value| counted beyond")
    parser.add_argument("--velocity-index", type=int, default=8, help="pose: the forward velocity (HalfCheetah's)")
    args = parser.parse_args()
    if args.command in ("policy-states", "replay", "pose", "critic") and args.model is None:
        parser.error(f"{args.command} needs --model, the zip of a trained MoDAP (a benchmark job's model.zip)")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    commands = {
        "pretrain": cmd_pretrain, "train": cmd_train, "falls": cmd_falls, "policy-states": cmd_policy_states,
        "replay": cmd_replay, "pose": cmd_pose, "critic": cmd_critic,
    }  # fmt: skip
    commands[args.command](args)


if __name__ == "__main__":
    main()
