"""Recurrent (GRU) policies shared by the offline algorithms (policies.py), and the buffer of real data that runs their
encoders (buffers.py)."""

from sb3_modap.common.recurrent.policies import GruEncoder, MlpGruPolicy, RecurrentActor, RecurrentCritic

__all__ = ["GruEncoder", "MlpGruPolicy", "RecurrentActor", "RecurrentCritic"]
