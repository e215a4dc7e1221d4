"""sb3-modap: MoDAP (Model-based Diverse Adaptive Policy learning, IJCAI-24) for offline RL, SB3 style."""

import os

from sb3_modap.common.diversity import DiversityRegularizer, MutualInformationRegularizer
from sb3_modap.common.dynamics import DynamicsEnsemble
from sb3_modap.modap import MlpGruPolicy, MoDAP

with open(os.path.join(os.path.dirname(__file__), "version.txt")) as file_handler:
    __version__ = file_handler.read().strip()

__all__ = ["DiversityRegularizer", "DynamicsEnsemble", "MlpGruPolicy", "MoDAP", "MutualInformationRegularizer", "__version__"]
