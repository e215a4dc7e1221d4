"""The checks of MoDAP's constructor arguments: each fails at construction, naming the argument, value and range."""

from __future__ import annotations

import math
from typing import Any

from sb3_modap.common.checks import as_float, as_int, check_numbers

# integer arguments and their minimum; real ones and their interval (low, high, low open, high open)
_INT_ARGUMENTS = dict.fromkeys(
    ("batch_size", "target_update_interval", "n_models", "n_init_models", "rollout_length", "rollout_batch_size",
     "rollout_freq", "model_retain_iterations", "hidden_refresh_freq", "diversity_batch_size", "dynamics_batch_size"), 1,
) | {"model_update_steps": 0, "bc_warmup_steps": 0}  # fmt: skip
_REAL_ARGUMENTS = dict(
    tau=(0.0, 1.0, True, False), gamma=(0.0, 1.0, False, True), real_ratio=(0.0, 1.0, False, False),
    diversity_coef=(0.0, math.inf, False, False), fidelity_coef=(0.0, math.inf, False, False),
    uncertainty_penalty=(0.0, math.inf, False, False), actor_bc_coef=(0.0, math.inf, False, False),
    obs_clip_margin=(0.0, math.inf, False, False), actor_average_tau=(0.0, 1.0, False, False),
)  # fmt: skip


DIVERSITY_STARTS = ("data", "model")
UNCERTAINTY_NORMALIZATIONS = (None, "data")
_NOT_DYNAMICS_KWARGS = {"n_models", "n_init_models", "obs_dim", "action_dim", "device"}


def check_diversity_starts(value: Any) -> str:
    """``value`` if it is a valid ``diversity_starts``; raises ``ValueError`` naming the choices otherwise."""
    if value not in DIVERSITY_STARTS:
        raise ValueError(f"diversity_starts must be 'data' (dataset states) or 'model' (the model buffer's), got {value!r}")
    return value


def check_uncertainty_settings(normalization: Any, quantile: Any) -> tuple[str | None, float | None]:
    """``uncertainty_normalization`` and ``rollout_uncertainty_quantile`` if valid (the quantile a float); raises
    ``ValueError`` naming the bad one. Also run at use: ``load(path, **kwargs)`` sets attributes unchecked."""
    if normalization not in UNCERTAINTY_NORMALIZATIONS:
        raise ValueError(
            "uncertainty_normalization must be 'data' (divide by the dataset's mean uncertainty) or None (the raw "
            f"std norm), got {normalization!r}"
        )
    if quantile is None:
        return normalization, None
    if isinstance(quantile, bool):
        raise ValueError(f"rollout_uncertainty_quantile must be a quantile in [0, 1] or None, got {quantile!r}")
    return normalization, as_float("rollout_uncertainty_quantile", quantile, 0.0, 1.0, False, False)


def check_compile_update(value: Any) -> bool | dict[str, Any]:
    """``value`` if it is a valid ``compile_update`` (a bool, or a dict of ``torch.compile`` keyword arguments); raises
    ``ValueError`` otherwise."""
    if isinstance(value, bool | dict):
        return value
    raise ValueError(
        f"compile_update must be True, False or a dict of torch.compile arguments (dict(mode='max-autotune')), got {value!r}"
    )


def check_arguments(arguments: dict[str, Any]) -> dict[str, Any]:
    """The constructor arguments that have a range or a set of values, checked (integral floats become ints); raises
    ``ValueError`` naming the bad one."""
    checked = check_numbers(arguments, _INT_ARGUMENTS, _REAL_ARGUMENTS)
    if checked["n_models"] > checked["n_init_models"]:
        raise ValueError(f"Need n_models <= n_init_models, got {checked['n_models']} and {checked['n_init_models']}")
    horizon = arguments["rollout_horizon"]
    checked["rollout_horizon"] = None if horizon is None else as_int("rollout_horizon", horizon, checked["rollout_length"])
    if horizon is not None and checked["rollout_horizon"] % checked["rollout_length"]:
        raise ValueError(f"rollout_horizon must be a multiple of rollout_length={checked['rollout_length']}, got {horizon!r}")
    checked["diversity_starts"] = check_diversity_starts(arguments["diversity_starts"])
    checked["compile_update"] = check_compile_update(arguments["compile_update"])
    checked["uncertainty_normalization"], checked["rollout_uncertainty_quantile"] = check_uncertainty_settings(
        arguments["uncertainty_normalization"], arguments["rollout_uncertainty_quantile"]
    )
    for key in sorted(set(arguments["dynamics_kwargs"] or {}) & _NOT_DYNAMICS_KWARGS):
        raise ValueError(f"Pass {key!r} to MoDAP itself, not in dynamics_kwargs")
    source = arguments["rollout_source"]
    if source is not None and not callable(getattr(source, "rollout", None)):
        raise TypeError(
            f"rollout_source must have a rollout(policy, starts) -> (segments, stats) method, got {type(source).__name__}"
        )
    return checked
