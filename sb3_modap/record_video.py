"""
Record a video of a MoDAP agent trained with ``python -m sb3_modap.train``:
``python -m sb3_modap.record_video --env Pendulum-v1 -n 200``.

rl_zoo3's ``record_video`` command line (every flag of ``python -m rl_zoo3.record_video``), with ``"modap"``
registered and ``--folder`` defaulting to ``logs``. Rendering needs the env's extra (``pygame`` for the classic
control envs, MuJoCo with an OpenGL backend such as ``MUJOCO_GL=egl`` for the MuJoCo envs) and ``moviepy``.
"""

from sb3_modap.zoo import main

if __name__ == "__main__":
    main("record_video")
