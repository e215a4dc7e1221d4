"""
Train MoDAP with the RL Zoo: ``python -m sb3_modap.train --algo modap --env Pendulum-v1``.

rl_zoo3's ``train`` command line (every flag of ``python -m rl_zoo3.train``), with ``"modap"`` registered and
``--conf-file`` defaulting to sb3-modap's ``zoo_configs/modap.yml``. ``-n`` and ``--eval-freq`` count policy
gradient steps (training is offline).
"""

from rl_zoo3.train import train

from sb3_modap.zoo import main

if __name__ == "__main__":
    main("train", train)
