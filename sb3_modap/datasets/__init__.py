"""
Make and import Minari datasets: record random or saved SB3 policies in Gymnasium environments, run a D4RL-style
recipe, or import D4RL, NeoRL, numpy and SB3 replay-buffer data.

- :mod:`~sb3_modap.datasets.episodes`: run a policy for env episodes, evaluate its returns;
- :mod:`~sb3_modap.datasets.writing`: write Minari datasets (:func:`collect_dataset`);
- :mod:`~sb3_modap.datasets.sb3_models`: load a model saved by any SB3 algorithm;
- :mod:`~sb3_modap.datasets.recipe`: the D4RL recipe (:func:`d4rl_recipe`);
- :mod:`~sb3_modap.datasets.importers`: D4RL hdf5, NeoRL, numpy arrays and SB3 replay buffers into Minari.
"""

from sb3_modap.common.d4rl import D4RL_REFERENCE_SCORES, RECIPE_DATASETS, reference_scores
from sb3_modap.datasets.episodes import evaluate_returns
from sb3_modap.datasets.importers import import_arrays, import_d4rl, import_neorl, import_npz, import_replay_buffer
from sb3_modap.datasets.recipe import d4rl_recipe
from sb3_modap.datasets.sb3_models import load_sb3_model
from sb3_modap.datasets.writing import collect_dataset

__all__ = [
    "D4RL_REFERENCE_SCORES",
    "RECIPE_DATASETS",
    "collect_dataset",
    "d4rl_recipe",
    "evaluate_returns",
    "import_arrays",
    "import_d4rl",
    "import_neorl",
    "import_npz",
    "import_replay_buffer",
    "load_sb3_model",
    "reference_scores",
]
