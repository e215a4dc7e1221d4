"""Print a Minari dataset's size, mean episode return and its D4RL-normalised value (the dataset's ref scores)."""

import sys

import minari
import numpy as np

for dataset_id in sys.argv[1:]:
    ds = minari.load_dataset(dataset_id)
    returns = np.array([ep.rewards.sum() for ep in ds.iterate_episodes()])
    lengths = np.array([len(ep.rewards) for ep in ds.iterate_episodes()])
    terminated = np.array([bool(ep.terminations[-1]) for ep in ds.iterate_episodes()])
    meta = ds.storage.metadata
    lo, hi = meta.get("ref_min_score"), meta.get("ref_max_score")
    norm = 100 * (returns.mean() - lo) / (hi - lo) if lo is not None else float("nan")
    print(
        f"{dataset_id}: {ds.total_steps} steps, {ds.total_episodes} episodes (terminated {terminated.mean():.0%}), "
        f"episode length mean {lengths.mean():.0f} (min {lengths.min()}, max {lengths.max()}), "
        f"return mean {returns.mean():.1f} +/- {returns.std():.1f}, normalised {norm:.1f} (refs {lo}, {hi})"
    )
