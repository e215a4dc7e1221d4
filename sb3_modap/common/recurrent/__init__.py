"""Recurrent (GRU) policies shared by the offline algorithms."""

from sb3_modap.common.recurrent.policies import GruEncoder, MlpGruPolicy, RecurrentActor, RecurrentCritic

__all__ = ["GruEncoder", "MlpGruPolicy", "RecurrentActor", "RecurrentCritic"]
