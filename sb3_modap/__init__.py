"""sb3-modap: MoDAP (Model-based Diverse Adaptive Policy learning, IJCAI-24) for offline RL, SB3 style."""

import os

from sb3_modap.common import moved_paths

# before anything else: the old import paths of moved modules resolve (with a warning) from here on
moved_paths.install()

from sb3_modap.common.dynamics import DynamicsEnsemble  # noqa: E402
from sb3_modap.modap import MlpGruPolicy, MoDAP  # noqa: E402
from sb3_modap.modap.diversity import (  # noqa: E402
    DiversityRegularizer,
    MutualInformationRegularizer,
    OffSupportDisagreementRegularizer,
)

with open(os.path.join(os.path.dirname(__file__), "version.txt")) as file_handler:
    __version__ = file_handler.read().strip()

__all__ = [
    "DiversityRegularizer",
    "DynamicsEnsemble",
    "MlpGruPolicy",
    "MoDAP",
    "MutualInformationRegularizer",
    "OffSupportDisagreementRegularizer",
    "__version__",
]
