from sb3_modap.modap.modap import MoDAP
from sb3_modap.modap.policies import MlpGruPolicy

__all__ = ["MlpGruPolicy", "MoDAP"]
