"""Policy aliases of MoDAP (the recurrent SAC policy lives in ``sb3_modap.common.recurrent.policies``)."""

from sb3_modap.common.recurrent.policies import GruEncoder, MlpGruPolicy, RecurrentActor, RecurrentCritic

__all__ = ["GruEncoder", "MlpGruPolicy", "RecurrentActor", "RecurrentCritic"]
