"""
Replay a MoDAP agent trained with ``python -m sb3_modap.train``: ``python -m sb3_modap.enjoy --env Pendulum-v1``.

rl_zoo3's ``enjoy`` command line (every flag of ``python -m rl_zoo3.enjoy``), with ``"modap"`` registered and
``--folder`` defaulting to ``logs`` (where ``train`` saves); the GRU state is carried across steps and reset at
episode starts.
"""

from rl_zoo3.enjoy import enjoy

from sb3_modap.zoo import main

if __name__ == "__main__":
    main("enjoy", enjoy)
