"""A suite's outputs from its job results: ``table.md``, ``curves.png`` and, for a sweep, ``sweep.png``."""

from __future__ import annotations

import glob
import os
from collections import defaultdict
from typing import Any

import numpy as np

from sb3_modap.benchmark.spec import TRAINED_ACTOR_SUFFIX, method_label, point_label
from sb3_modap.common.save_util import atomic_path


def _score(point: dict[str, Any]) -> float:
    """A curve point's normalised score, or its return for a dataset without reference scores."""
    score = point.get("normalized_score")
    return float(point["mean_return"] if score is None else score)


def _has_scores(results: list[dict[str, Any]]) -> bool:
    return any(r.get("final_score") is not None for r in results if r.get("status") == "done")


def _groups(results: list[dict[str, Any]]) -> dict[tuple[str, str, str], list[dict[str, Any]]]:
    """The finished results by (dataset, sweep point, method), in the order they come."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = defaultdict(list)
    for result in results:
        if result.get("status") == "done":
            groups[(result["dataset"], point_label(result.get("point") or {}), result["method"])].append(result)
    return groups


def _mean_std(values: list[float]) -> str:
    return f"{np.mean(values):.1f} ± {np.std(values):.1f}"


def dataset_scores(dataset_ids: list[str]) -> dict[str, float]:
    """
    The behaviour data's level: each dataset's mean episode return, normalised with its reference scores.

    :param dataset_ids: Minari dataset ids
    :return: the score of each dataset found on this machine with reference scores (others are left out: a
        cluster's results can be reported where its data are not)
    """
    from sb3_modap.common.data import load_offline_data
    from sb3_modap.common.dataset_errors import DatasetError

    scores = {}
    for dataset_id in dict.fromkeys(dataset_ids):
        try:
            data = load_offline_data(dataset_id)
        except (DatasetError, OSError, ValueError):
            continue
        score = data.normalized_score(float(np.add.reduceat(data.rewards, data.episode_starts).mean()))
        if score is not None:
            scores[dataset_id] = float(score)
    return scores


def with_trained_actor_results(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """
    ``results`` and, for each finished job that acted with an averaged actor (``actor_average_tau``), the same job
    scored with its trained actor on the same starts (its curve's ``trained_actor_*`` scores), as the method
    ``<method>:trained-actor``: what the averaging changes, from one training run.

    :param results: the job results
    :return: the results, then the trained actors' (none for jobs without an averaged actor)
    """
    trained, derived = [], {result["job_id"] for result in results if result.get("method", "").endswith(TRAINED_ACTOR_SUFFIX)}
    for result in results:
        curve = result.get("curve") or []
        if result.get("status") != "done" or not curve or "trained_actor_mean_return" not in curve[-1]:
            continue
        if result.get("method", "").endswith(TRAINED_ACTOR_SUFFIX) or result.get("job_id") in derived:
            continue  # already the trained actor's, or listed with it
        # the evaluation's per-episode returns and lengths are the averaged actor's: not carried over
        per_episode = {"returns", "lengths", "std_return"}
        points = [
            {key: value for key, value in point.items() if not key.startswith("trained_actor_") and key not in per_episode}
            | {"mean_return": point["trained_actor_mean_return"],
               "normalized_score": point.get("trained_actor_normalized_score")}
            for point in curve if "trained_actor_mean_return" in point
        ]  # fmt: skip
        trained.append({
            **result, "method": result["method"] + TRAINED_ACTOR_SUFFIX, "curve": points,
            "final_return": points[-1]["mean_return"], "final_score": points[-1]["normalized_score"],
        })  # fmt: skip
    return [*results, *trained]


def _curve_tables(results: list[dict[str, Any]]) -> list[str]:
    """Every finished job's curve, one row per seed, one table per dataset (and sweep point): the score at each step."""
    lines: list[str] = []
    by_dataset: dict[tuple[str, str], list[tuple[str, dict[str, Any]]]] = defaultdict(list)
    for (dataset, point, method), group in _groups(results).items():
        by_dataset[(dataset, point)] += [(method, result) for result in sorted(group, key=lambda r: r.get("seed", 0))]
    for (dataset, point), rows in by_dataset.items():
        steps = sorted({p["step"] for _, result in rows for p in result["curve"]})
        lines += ["", f"Curves on `{dataset}`{f' ({point})' if point else ''}, each seed:", ""]
        lines += [f"| method | seed | {' | '.join(map(str, steps))} |", f"| --- | --- |{' ---: |' * len(steps)}"]
        for method, result in rows:
            scores = {p["step"]: _score(p) for p in result["curve"]}
            cells = [f"{scores[step]:.1f}" if step in scores else "" for step in steps]
            lines.append(f"| {method_label(method)} | {result.get('seed', '')} | {' | '.join(cells)} |")
    return lines


def data_level_rows(
    results: list[dict[str, Any]], data_scores: dict[str, float], hold_fraction: float = 0.8, last_n: int = 3
) -> list[dict[str, Any]]:
    """
    Each (dataset, sweep point, method) against its behaviour data: the first step at which each seed's curve reached
    the data's normalised return, whether its last ``last_n`` evaluations all stay at ``hold_fraction`` of it or above,
    and the mean of those evaluations over the seeds (a data level at or below 0 must be kept whole).

    :param results: the job results
    :param data_scores: the behaviour data's normalised return per dataset (:func:`dataset_scores`)
    :param hold_fraction: the fraction of the data's level that the last evaluations must keep
    :param last_n: how many of the last evaluations count
    :return: one dict per group: ``dataset``, ``point``, ``method``, ``data``, ``steps``, ``reached_at`` (a step or
        ``None`` per seed), ``held`` (per seed), ``last_mean`` (the mean over seeds of each seed's last-``last_n`` mean)
    """
    rows = []
    for (dataset, point, method), group in _groups(results).items():
        if dataset not in data_scores or not _has_scores(group):
            continue
        level = data_scores[dataset]
        reached_at, held, last_means, steps = [], [], [], []
        for result in sorted(group, key=lambda r: r.get("seed", 0)):
            curve = sorted(result["curve"], key=lambda p: p["step"])
            scores = [_score(p) for p in curve]
            reached_at.append(next((p["step"] for p, score in zip(curve, scores) if score >= level), None))
            last = scores[-last_n:]
            threshold = hold_fraction * level if level > 0 else level
            held.append(len(last) == last_n and min(last) >= threshold)
            last_means.append(float(np.mean(last)))
            steps.append(curve[-1]["step"])
        rows.append(dict(
            dataset=dataset, point=point, method=method, data=level, steps=steps, reached_at=reached_at, held=held,
            last_mean=float(np.mean(last_means)),
        ))  # fmt: skip
    return rows


def _episode_normalisation(curve: list[dict[str, Any]]) -> tuple[float, float] | None:
    """``(scale, offset)`` of the job's own normalisation (``score = scale * return + offset``), from two evaluations
    of its curve with different mean returns; ``None`` when it has no two such."""
    scored = {p["mean_return"]: p["normalized_score"] for p in curve if p.get("normalized_score") is not None}
    if len(scored) < 2:
        return None
    (low_return, low_score), (high_return, high_score) = min(scored.items()), max(scored.items())
    scale = (high_score - low_score) / (high_return - low_return)
    return scale, low_score - scale * low_return


def _episode_scores(curve: list[dict[str, Any]], points: list[dict[str, Any]]) -> list[float] | None:
    """The normalised return of every episode of ``points`` (evaluations of ``curve``), by the job's own
    normalisation; ``None`` where it has none or a point has no per-episode returns."""
    normalisation = _episode_normalisation(curve)
    if normalisation is None or not all("returns" in p for p in points):
        return None
    scale, offset = normalisation
    return [scale * value + offset for p in points for value in p["returns"]]


def episodes_below_level(
    results: list[dict[str, Any]], data_scores: dict[str, float], fraction: float = 0.5
) -> list[dict[str, Any]]:
    """
    Per (dataset, sweep point, method): the evaluation episodes, from each seed's first evaluation at the data's level
    on, whose normalised return is below ``fraction`` of that level, out of all of them. A mean over a few episodes
    hides whether a dip is one episode that failed (a fall, a flip) or a policy that got worse everywhere.

    :param results: the job results (those without per-episode returns, the trained-actor rows, are left out)
    :param data_scores: the behaviour data's normalised return per dataset (:func:`dataset_scores`)
    :param fraction: of the data's level
    :return: one dict per group: ``dataset``, ``point``, ``method``, ``below``, ``episodes``
    """
    rows = []
    for (dataset, point, method), group in _groups(results).items():
        level = data_scores.get(dataset)
        below = episodes = 0
        for result in group:
            curve = sorted(result["curve"], key=lambda p: p["step"])
            if level is None:
                continue
            reached = [p["step"] for p in curve if p.get("normalized_score") is not None and p["normalized_score"] >= level]
            scores = _episode_scores(curve, [p for p in curve if reached and p["step"] >= reached[0]])
            if scores:
                below += sum(score < fraction * level for score in scores)
                episodes += len(scores)
        if episodes:
            rows.append(dict(dataset=dataset, point=point, method=method, below=below, episodes=episodes))
    return rows


def late_scores(results: list[dict[str, Any]], from_step: int) -> list[dict[str, Any]]:
    """
    Per job: its evaluations from ``from_step`` on, as the mean of their normalised scores and as the median of their
    episodes' normalised returns. Two methods whose means differ by a few failed episodes have the same median; a
    gap in the medians is a gap in the typical episode.

    :param results: the job results (those without per-episode returns, the trained-actor rows, get no median)
    :param from_step: the first evaluation step counted
    :return: one dict per job with evaluations there: ``dataset``, ``point``, ``method``, ``seed``, ``mean``,
        ``median_episode`` (``None`` without per-episode returns), ``evaluations``
    """
    rows = []
    for (dataset, point, method), group in _groups(results).items():
        for result in sorted(group, key=lambda r: r.get("seed", 0)):
            curve = sorted(result["curve"], key=lambda p: p["step"])
            late = [p for p in curve if p["step"] >= from_step and p.get("normalized_score") is not None]
            if not late:
                continue
            scores = _episode_scores(curve, late)
            median = None if scores is None else float(np.median(scores))
            mean = float(np.mean([p["normalized_score"] for p in late]))
            rows.append(dict(dataset=dataset, point=point, method=method, seed=result.get("seed"), mean=mean,
                             median_episode=median, evaluations=len(late)))  # fmt: skip
    return rows


def data_level_table(results: list[dict[str, Any]], data_scores: dict[str, float]) -> list[str]:
    """The markdown of :func:`data_level_rows` (none without a data level), as in ``table.md``."""
    rows = data_level_rows(results, data_scores)
    if not rows:
        return []
    lines = [
        "",
        "Against the behaviour data: the step at which each seed first reached the data's level (-: not yet), "
        "whether its last 3 evaluations all stayed at 80% of it or above, and their mean over the seeds:",
        "",
    ]
    lines += ["| dataset (data) | sweep point | method | steps | reached at | held | last-3 mean |",
              "| --- | --- | --- | --- | --- | --- | ---: |"]  # fmt: skip
    for row in rows:
        reached = " / ".join("-" if step is None else str(step) for step in row["reached_at"])
        held = f"{sum(row['held'])} of {len(row['held'])}"
        steps = "/".join(map(str, sorted(set(row["steps"]))))
        label = method_label(row["method"])
        lines.append(
            f"| `{row['dataset']}` ({row['data']:.1f}) | {row['point']} | {label} | {steps} | {reached} | {held} | "
            f"{row['last_mean']:.1f} |"
        )
    return lines


def write_table(results: list[dict[str, Any]], path: str, data_scores: dict[str, float] | None = None) -> str:
    """
    ``table.md``: the final normalised score, mean ± std over seeds (population std), per dataset, sweep point and
    method, with the number of seeds, gradient steps, updates/s and wall time; then each seed's curve, the behaviour
    data's level and the failed jobs and their errors.

    :param results: the job results (:func:`~sb3_modap.benchmark.runner.run_suite`)
    :param path: the file to write
    :param data_scores: the behaviour data's normalised return per dataset (:func:`dataset_scores`)
    :return: the markdown text
    """
    metric = "normalised score" if _has_scores(results) else "return (no reference scores)"
    sweep = any(result.get("point") for result in results)
    head = ["dataset", *(["sweep point"] if sweep else []), "method", f"final {metric}", "seeds", "steps"]
    lines = [
        f"| {' | '.join([*head, 'updates/s', 'wall (s)'])} |",
        f"| {' | '.join(['---'] * (len(head) + 2))} |",
    ]
    for (dataset, point, method), group in _groups(results).items():
        finals = [r["final_score"] if r.get("final_score") is not None else r["final_return"] for r in group]
        steps = sorted({r["steps"] for r in group})
        rates = [r["updates_per_s"] for r in group if r.get("updates_per_s")]
        cells = [f"`{dataset}`", *([point] if sweep else []), method_label(method), _mean_std(finals)]
        cells += [str(len(group)), "/".join(map(str, steps)), f"{np.mean(rates):.1f}" if rates else "n/a"]
        cells.append(f"{np.mean([r['wall_s'] for r in group]):.0f}")
        lines.append(f"| {' | '.join(cells)} |")
    lines += _curve_tables(results)
    if data_scores:
        lines += data_level_table(results, data_scores)
        lines += ["", "The behaviour data (mean episode return, normalised): " + ", ".join(
            f"`{dataset}` {score:.1f}" for dataset, score in data_scores.items()
        ) + "."]  # fmt: skip
    failed = [r for r in results if r.get("status") != "done"]
    if failed:
        lines += ["", f"{len(failed)} failed job(s) (rerun the same command to retry them):", ""]
        lines += [f"- `{r.get('job_id', '?')}`: {str(r.get('error') or 'unknown error').splitlines()[0]}" for r in failed]
    text = "\n".join(lines) + "\n"
    with atomic_path(path, "the results table") as tmp:
        tmp.write_text(text)
    return text


def _figure(n_panels: int, width: float = 5.0, height: float = 3.6) -> tuple[Any, list[Any]]:
    # a Figure without pyplot: no global backend is chosen, nothing opens a window
    from matplotlib.figure import Figure

    cols = min(n_panels, 3)
    rows = -(-n_panels // cols)
    figure = Figure(figsize=(width * cols, height * rows), layout="constrained")
    axes = figure.subplots(rows, cols, squeeze=False).ravel().tolist()
    for axis in axes[n_panels:]:
        axis.set_visible(False)
    return figure, axes[:n_panels]


def plot_curves(results: list[dict[str, Any]], path: str, data_scores: dict[str, float] | None = None) -> None:
    """
    ``curves.png``: normalised score against gradient steps, mean ± std over seeds per method (and sweep point),
    one panel per dataset (steps where every seed was evaluated), with the behaviour data's level dashed.

    :param results: the job results
    :param path: the image to write
    :param data_scores: the behaviour data's normalised return per dataset (:func:`dataset_scores`)
    """
    groups = _groups(results)
    datasets = list(dict.fromkeys(dataset for dataset, _, _ in groups))
    if not datasets:
        return
    figure, axes = _figure(len(datasets))
    ylabel = "normalised score" if _has_scores(results) else "return"
    for axis, dataset in zip(axes, datasets):
        for (group_dataset, point, method), group in groups.items():
            if group_dataset != dataset:
                continue
            common = sorted(set.intersection(*({p["step"] for p in r["curve"]} for r in group)))
            by_step = [[_score(next(p for p in r["curve"] if p["step"] == step)) for r in group] for step in common]
            mean, std = np.mean(by_step, axis=1), np.std(by_step, axis=1)
            label = " ".join(
                filter(None, [method_label(method), point, f"({len(group)} seed{'s' if len(group) != 1 else ''})"])
            )
            (line,) = axis.plot(common, mean, label=label)
            axis.fill_between(common, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        if data_scores and dataset in data_scores and _has_scores(results):
            score = data_scores[dataset]
            axis.axhline(score, color="grey", linestyle="--", linewidth=1, label=f"behaviour data ({score:.1f})")
        axis.set_title(dataset)
        axis.set_xlabel("gradient steps")
        axis.set_ylabel(ylabel)
        axis.grid(alpha=0.3)
        axis.legend(fontsize="small")
    with atomic_path(path, "the figure") as tmp:
        figure.savefig(tmp, dpi=120, format="png")


def _axis_value(value: Any) -> Any:
    """A swept value as a key of the plot's axis: lists and dicts (``net_arch=[64,64]``) by their text."""
    return str(value) if isinstance(value, (list, dict)) else value


def plot_sweep(results: list[dict[str, Any]], path: str) -> bool:
    """
    ``sweep.png`` (the paper's Fig. 1): final score (mean ± std over seeds) against the rollout length ``k``, one
    line per value of the other swept settings (``n_models``: one line per ``n``), one panel per dataset and method.
    Without ``rollout_length`` in the sweep, the last swept setting is on the x axis.

    :param results: the job results
    :param path: the image to write
    :return: whether there was a sweep to plot
    """
    done = [r for r in results if r.get("status") == "done" and r.get("point")]
    if not done:
        return False
    # one panel per dataset, method and set of swept keys: a folder may hold several sweeps
    panels = list(dict.fromkeys((r["dataset"], r["method"], tuple(r["point"])) for r in done))
    figure, axes = _figure(len(panels))
    ylabel = "final normalised score" if _has_scores(results) else "final return"
    for axis, (dataset, method, keys) in zip(axes, panels):
        x_key = "rollout_length" if "rollout_length" in keys else keys[-1]
        line_keys = [key for key in keys if key != x_key]
        lines: dict[str, dict[Any, list[float]]] = defaultdict(lambda: defaultdict(list))
        for r in done:
            if (r["dataset"], r["method"], tuple(r["point"])) == (dataset, method, keys):
                label = " ".join(f"{key}={r['point'][key]}" for key in line_keys) or method
                lines[label][_axis_value(r["point"][x_key])].append(
                    r["final_score"] if r.get("final_score") is not None else r["final_return"]
                )
        xs_all = list(dict.fromkeys(x for by_x in lines.values() for x in by_x))
        numeric = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in xs_all)
        # numbers on a numeric axis; other values (None, names) at evenly spaced ticks, in the order swept
        position = {x: x if numeric else i for i, x in enumerate(xs_all)}
        axis.set_xticks([position[x] for x in xs_all])
        if not numeric:
            axis.set_xticklabels([str(x) for x in xs_all])
        for label, by_x in lines.items():
            xs = sorted(by_x, key=lambda x: position[x])
            means = [np.mean(by_x[x]) for x in xs]
            stds = [np.std(by_x[x]) for x in xs]
            axis.errorbar([position[x] for x in xs], means, yerr=stds, marker="o", capsize=3, label=label)
        axis.set_title(f"{dataset}: {method_label(method)}")
        axis.set_xlabel("rollout length k" if x_key == "rollout_length" else x_key)
        axis.set_ylabel(ylabel)
        axis.grid(alpha=0.3)
        axis.legend(fontsize="small")
    with atomic_path(path, "the figure") as tmp:
        figure.savefig(tmp, dpi=120, format="png")
    return True


def folder_results(results_dir: str, results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """
    ``results`` and the finished jobs of earlier runs in the same results folder (their JSON under ``jobs/``), so
    that a folder's reports describe all of it, not only its last command.

    :param results_dir: the suite's results folder
    :param results: this run's job results
    :return: ``results`` followed by the other finished jobs, by job id; of several jobs with the same dataset, sweep
        point, method and seed (another version's settings under the same labels), only this run's or the newest
    """
    from sb3_modap.benchmark.job import read_json

    def key(result: dict[str, Any]) -> tuple[Any, ...]:
        return result.get("dataset"), point_label(result.get("point") or {}), result.get("method"), result.get("seed")

    ours = {result.get("job_id") for result in results}
    # one result per dataset, point, method and seed: this run's, else the newest (a job of another version, whose
    # settings differ under the same labels, is not averaged with it)
    seen = {key(result) for result in results}
    earlier = []
    paths = sorted(glob.glob(os.path.join(results_dir, "jobs", "*.json")), key=os.path.getmtime, reverse=True)
    for path in paths:
        result = read_json(path)
        if result is not None and result.get("status") == "done" and result.get("job_id") not in ours:
            if key(result) not in seen:
                seen.add(key(result))
                earlier.append(result)
    return [*results, *sorted(earlier, key=lambda r: r.get("job_id", ""))]


def write_reports(results: list[dict[str, Any]], results_dir: str, data_scores: dict[str, float] | None = None) -> list[str]:
    """
    Write ``table.md``, ``curves.png`` and (for a sweep) ``sweep.png`` into ``results_dir``.

    :param results: the job results
    :param results_dir: the suite's results folder
    :param data_scores: the behaviour data's normalised return per dataset (:func:`dataset_scores`)
    :return: the paths written
    """
    os.makedirs(results_dir, exist_ok=True)
    results = with_trained_actor_results(results)
    paths = [os.path.join(results_dir, "table.md")]
    write_table(results, paths[0], data_scores)
    if _groups(results):
        paths.append(os.path.join(results_dir, "curves.png"))
        plot_curves(results, paths[-1], data_scores)
    if plot_sweep(results, os.path.join(results_dir, "sweep.png")):
        paths.append(os.path.join(results_dir, "sweep.png"))
    return paths
