"""
Upload a MoDAP agent trained with ``python -m sb3_modap.train`` to the Hugging Face Hub:
``python -m sb3_modap.push_to_hub --env Hopper-v5 -f logs/ -orga ORGANIZATION``.

rl_zoo3's ``push_to_hub`` (its flags, its repository layout) with ``"modap"`` registered and a model card that names
the dataset and the normalised score; see ``docs/hub.md``.
"""

from sb3_modap.hub import push_main

if __name__ == "__main__":
    push_main()
