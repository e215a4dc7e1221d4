"""
Download a MoDAP agent from the Hugging Face Hub into rl_zoo3's layout:
``python -m sb3_modap.load_from_hub --env Hopper-v5 -orga ORGANIZATION -f logs/``, then
``python -m sb3_modap.enjoy --env Hopper-v5 -f logs/``.

rl_zoo3's ``load_from_hub`` command line with ``"modap"`` registered (``--algo`` defaults to ``modap``, ``-f`` to
``logs``); see ``docs/hub.md``.
"""

from sb3_modap.hub import require_hub
from sb3_modap.zoo import main

if __name__ == "__main__":
    require_hub()  # the hub extra's check, with its install command
    main("load_from_hub")
