"""Test set-up shared by the whole suite."""

import atexit
import os
import shutil
import tempfile

# A private Minari root, set at import time: before any test module imports minari, so no test reads or writes
# the user's ~/.minari/datasets.
_MINARI_ROOT = tempfile.mkdtemp(prefix="sb3-modap-tests-minari-")
os.environ["MINARI_DATASETS_PATH"] = _MINARI_ROOT
atexit.register(shutil.rmtree, _MINARI_ROOT, ignore_errors=True)
os.environ.setdefault("OMP_NUM_THREADS", "1")
