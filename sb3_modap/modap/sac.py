"""SAC's entropy coefficient, shared by the SAC-based offline algorithms (as SB3's ``sac.py`` sets it up)."""

from __future__ import annotations

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_modap.common.buffers import masked_mean


def make_entropy_coefficient(
    ent_coef: str | float, target_entropy: str | float, action_space: spaces.Space, device: th.device, learning_rate: float
) -> tuple[float, th.Tensor | None, th.optim.Adam | None, th.Tensor]:
    """
    The entropy coefficient as SB3's SAC builds it.

    :param ent_coef: a fixed value, ``"auto"`` or ``"auto_<initial value>"`` to learn it
    :param target_entropy: ``"auto"`` (``-dim(A)``) or a value
    :param action_space: the action space
    :param device: torch device
    :param learning_rate: of the coefficient's optimiser
    :return: ``(target_entropy, log_ent_coef, optimizer, ent_coef_tensor)``; the two middle ones ``None`` when fixed
    """
    target = -float(np.prod(action_space.shape or ())) if target_entropy == "auto" else float(target_entropy)
    if isinstance(ent_coef, str) and ent_coef.startswith("auto"):
        init_value = float(ent_coef.split("_")[1]) if "_" in ent_coef else 1.0
        if init_value <= 0.0:
            raise ValueError("The initial value of ent_coef must be greater than 0")
        log_ent_coef = th.log(th.ones(1, device=device) * init_value).requires_grad_(True)
        return target, log_ent_coef, th.optim.Adam([log_ent_coef], lr=learning_rate), th.exp(log_ent_coef.detach())
    return target, None, None, th.tensor(float(ent_coef), device=device)


def entropy_coefficient_step(
    log_ent_coef: th.Tensor | None,
    optimizer: th.optim.Optimizer | None,
    fixed: th.Tensor,
    log_prob: th.Tensor,
    target_entropy: float,
    mask: th.Tensor,
) -> tuple[th.Tensor, th.Tensor | None]:
    """
    The coefficient for this step and, when it is learnt, one step of its loss (over the valid steps ``mask``).

    :return: ``(ent_coef, ent_coef_loss)``, the loss ``None`` for a fixed coefficient
    """
    if log_ent_coef is None or optimizer is None:
        return fixed, None
    ent_coef = th.exp(log_ent_coef.detach())
    loss = -(log_ent_coef * masked_mean((log_prob + target_entropy).detach(), mask))
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    return ent_coef, loss.detach()
