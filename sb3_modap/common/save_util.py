"""
Saving and loading: atomic writes (a file or folder is written beside its target and swapped in, so a failed write
loses nothing), the checks that name what is wrong with a saved zip, and the random generators' states a resumed
run continues from.
"""

from __future__ import annotations

import base64
import contextlib
import importlib
import inspect
import io
import json
import os
import pickletools
import random
import shutil
import tempfile
import uuid
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cloudpickle
import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm

__all__ = [
    "algorithm_classes",
    "atomic_directory",
    "atomic_path",
    "check_saved_zip",
    "existing_zip",
    "get_rng_state",
    "load_buffer_state",
    "pickled_globals",
    "rank_algorithms",
    "save_buffer_state",
    "saved_algorithm",
    "saved_policy_class",
    "set_rng_state",
    "writable_error",
]

# the packages whose algorithms a saved zip may come from (imported by name: any of them may be missing)
_ALGORITHM_PACKAGES = ("stable_baselines3", "sb3_contrib", "sb3_modap")


def writable_error(path: str | os.PathLike, exc: OSError, what: str = "") -> OSError:
    """
    The same kind of ``OSError`` (``PermissionError``, ``FileNotFoundError``, ...) with a message that names ``path``.

    :param path: the file or folder that could not be written
    :param exc: the error raised by the write
    :param what: what was being written (``"the dynamics ensemble"``), for the message
    :return: the error to raise (``from exc``)
    """
    reason = exc.strerror or str(exc)
    message = f"Could not write {what + ' to ' if what else ''}{os.fspath(path)}: {reason}"
    if exc.errno is None:
        return OSError(message)
    # OSError(errno, ...) builds the matching subclass (PermissionError for EACCES, ...)
    return OSError(exc.errno, message, os.fspath(path))


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, what: str = "") -> Iterator[Path]:
    """
    Write a file atomically: yield a temporary path beside ``path``; on success it replaces ``path`` (``os.replace``),
    on any error it is removed and ``path`` is left as it was.

    :param path: the file to write
    :param what: what is written, for error messages
    :return: the temporary path to write to
    """
    target = Path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        # hidden, same folder (so the same file system: os.replace is atomic), never a name a reader looks for
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as exc:
        raise writable_error(target, exc, what) from exc
    os.close(fd)
    tmp = Path(tmp_name)
    # mkstemp makes the file private (0600): give it the mode an ordinary write would (0666 less the umask)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        yield tmp
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike, what: str = "") -> Iterator[Path]:
    """
    Write a folder atomically: yield an empty hidden staging folder beside ``path``; on success it takes the place
    of ``path`` (an existing ``path`` is moved aside first and deleted only once the new one is in place), on any
    error it is deleted and ``path`` is left as it was.

    :param path: the folder to write
    :param what: what is written, for error messages
    :return: the staging folder to fill
    """
    target = Path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".staging", dir=target.parent))
    except OSError as exc:
        raise writable_error(target, exc, what) from exc
    try:
        yield staging
        old = target.with_name(f".{target.name}.{uuid.uuid4().hex[:8]}.old") if target.exists() else None
        if old is not None:
            os.rename(target, old)
        try:
            os.rename(staging, target)
        except BaseException:
            if old is not None:
                os.rename(old, target)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


# ---------------------------------------------------------------------------------------------- reading saved zips
def existing_zip(path: str | os.PathLike) -> Path:
    """
    The saved model's path: ``path``, else ``path.zip`` (SB3's rule).

    :param path: the path given to ``load``
    :return: the file
    :raises FileNotFoundError: naming ``path`` when neither exists
    """
    given = Path(path)
    if given.is_file():
        return given
    with_suffix = given.with_name(given.name + ".zip")
    if not given.suffix and with_suffix.is_file():
        return with_suffix
    tried = f" (nor {with_suffix})" if not given.suffix else ""
    raise FileNotFoundError(f"No saved model at {str(given)!r}{tried}")


def pickled_globals(payload: bytes) -> list[str]:
    """
    The ``module.name`` globals a pickle refers to, in order (to name a class that cannot be imported).

    :param payload: the pickle's bytes
    :return: the names, without the pickle machinery's own (``copyreg``, ``builtins``, ...); none for a damaged pickle
    """
    found, strings = [], []
    try:
        for opcode, arg, _ in pickletools.genops(payload):
            if opcode.name in ("SHORT_BINUNICODE", "BINUNICODE", "UNICODE", "BINUNICODE8"):
                strings.append(str(arg))
            elif opcode.name == "STACK_GLOBAL" and len(strings) >= 2:
                found.append(f"{strings[-2]}.{strings[-1]}")
            elif opcode.name == "GLOBAL":
                found.append(str(arg).replace(" ", "."))
    except Exception:  # a damaged pickle only means no names
        pass
    return [name for name in found if not name.startswith(("copyreg.", "builtins.", "cloudpickle.", "_codecs."))]


def algorithm_classes() -> list[type[BaseAlgorithm]]:
    """
    The algorithms of SB3, sb3-contrib and sb3-modap that are installed (their packages' ``__all__``).

    :return: the classes, SB3's first
    """
    classes: list[type[BaseAlgorithm]] = []
    for package in _ALGORITHM_PACKAGES:
        try:
            module = importlib.import_module(package)
        except ImportError:
            continue
        for name in getattr(module, "__all__", dir(module)):
            obj = getattr(module, name, None)
            if isinstance(obj, type) and issubclass(obj, BaseAlgorithm) and obj not in classes:
                classes.append(obj)
    return classes


def saved_policy_class(data: dict[str, Any]) -> type | None:
    """
    The policy class a zip's ``data`` entry pickled.

    :param data: the zip's ``data`` (parsed JSON)
    :return: the class, ``None`` when it is missing or cannot be unpickled here
    """
    try:
        return cloudpickle.loads(base64.b64decode(data["policy_class"][":serialized:"].encode()))
    except Exception:  # an unreadable or missing entry only means no hint
        return None


def rank_algorithms(classes: list[type[BaseAlgorithm]], data: dict[str, Any]) -> list[type[BaseAlgorithm]]:
    """
    The algorithms most likely to have saved a zip, most likely first: those whose policy aliases hold the saved
    policy class, then by the share of their constructor arguments that the zip saved.

    :param classes: the candidates (:func:`algorithm_classes`)
    :param data: the zip's ``data`` (parsed JSON)
    :return: the candidates, sorted
    """
    policy_class = saved_policy_class(data)

    def score(cls: type[BaseAlgorithm]) -> tuple[int, float, int]:
        aliases = tuple(getattr(cls, "policy_aliases", {}).values())
        if policy_class is not None and policy_class in aliases:
            match = 2
        else:
            match = int(isinstance(policy_class, type) and issubclass(policy_class, aliases))
        # PPO and A2C share a policy class: tell them apart by their constructor arguments, which `save` keeps (the
        # more of them, the more specific: TD3 before DDPG, whose arguments are a subset).
        params = set(inspect.signature(cls.__init__).parameters) - {"self", "policy", "env", "device", "_init_setup_model"}
        saved = sum(name in data or f"_{name}" in data for name in params)
        return match, saved / max(len(params), 1), saved

    return sorted(classes, key=score, reverse=True)


def saved_algorithm(data: dict[str, Any]) -> str:
    """
    A phrase naming the algorithm that most likely wrote a zip's ``data``.

    :param data: the zip's ``data`` (parsed JSON)
    :return: e.g. ``"a SAC model (policy SACPolicy)"``
    """
    policy_class = saved_policy_class(data)
    policy = f" (policy {policy_class.__name__})" if isinstance(policy_class, type) else ""
    ranked = rank_algorithms(algorithm_classes(), data)
    return f"a {ranked[0].__name__} model{policy}" if ranked else f"another algorithm's model{policy}"


def check_saved_zip(path: Path, algorithm: str, custom_objects: dict[str, Any] | None) -> set[str]:
    """
    Refuse, with the real cause, a zip that SB3's ``load`` would fail on with a misleading message: not a zip, an
    incomplete one, another algorithm's model, or an object whose class cannot be imported here.

    :param path: the zip file
    :param algorithm: the name of the class loading it (``"MoDAP"``)
    :param custom_objects: the objects replacing saved ones (not checked)
    :return: the names of the attributes the zip saved
    """
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{str(path)!r} is not a zip file: it is not a model written by {algorithm}.save().")
    with zipfile.ZipFile(path) as archive:
        names = archive.namelist()
        if "data" not in names:
            raise ValueError(f"{str(path)!r} is a zip without the 'data' entry of SB3 models: not a saved model.")
        data = json.loads(archive.read("data"))
    if "dataset_id" not in data:  # every OfflineAlgorithm saves it
        raise ValueError(f"{str(path)!r} holds {saved_algorithm(data)}, not a {algorithm} model: load it with that class.")
    if "policy.pth" not in names:
        raise ValueError(
            f"{str(path)!r} has no policy.pth (its entries: {', '.join(names)}): the zip is incomplete (an interrupted "
            "copy?). Use another copy or checkpoint."
        )
    replaced = set(custom_objects or {})
    for key, item in data.items():
        # lr_schedule is rebuilt from learning_rate; every other object changes the model when it is lost
        if key in replaced or key == "lr_schedule" or not isinstance(item, dict) or ":serialized:" not in item:
            continue
        payload = base64.b64decode(item[":serialized:"].encode())
        try:
            cloudpickle.loads(payload)
        except (ImportError, AttributeError) as exc:
            classes = pickled_globals(payload)
            what = f"an instance of {classes[0]}" if classes else "an object"
            raise ValueError(
                f"Cannot load {str(path)!r}: its saved {key!r} is {what}, which cannot be imported here "
                f"({type(exc).__name__}: {exc}). Make its module importable, or replace it: "
                f"{algorithm}.load(path, custom_objects={{{key!r}: ...}})."
            ) from exc
        except Exception:  # SB3 warns about these and keeps the default
            continue
    return set(data)


# ---------------------------------------------------------------------------------------------- buffered data
def save_buffer_state(state: dict[str, Any], path: str | os.PathLike | io.BufferedIOBase) -> None:
    """
    Write a buffer's state (CPU tensors and plain values) with ``torch.save``, atomically.

    :param state: the state, with its ``"format"``
    :param path: the file (``.pkl`` is appended when it has no suffix, as SB3 does) or a file object
    """
    if isinstance(path, io.BufferedIOBase):
        th.save(state, path)  # type: ignore[arg-type]
        return
    target = Path(path)
    target = target if target.suffix else target.with_name(target.name + ".pkl")
    with atomic_path(target, "the replay buffer") as tmp:
        th.save(state, tmp)


def load_buffer_state(path: str | os.PathLike | io.BufferedIOBase, expected: str, writer: str) -> dict[str, Any]:
    """
    Read what :func:`save_buffer_state` wrote (tensors only: ``weights_only``), refusing another file with its cause.

    :param path: the file (``path.pkl`` when ``path`` has no suffix and does not exist) or a file object
    :param expected: the state's ``"format"``
    :param writer: what writes such files, for the messages (``"MoDAP.save_replay_buffer()"``)
    :return: the state
    """
    source: Any = path
    if isinstance(path, str | os.PathLike):
        source = Path(path)
        if not source.exists() and not source.suffix and source.with_name(source.name + ".pkl").exists():
            source = source.with_name(source.name + ".pkl")
        if not source.exists():
            raise FileNotFoundError(f"No replay buffer at {str(path)!r}")
    try:
        state = th.load(source, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"{str(path)!r} is not a buffer written by {writer}: {exc}") from exc
    if not isinstance(state, dict) or state.get("format") != expected:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise ValueError(f"{str(path)!r} is not a {expected} (found {found!r}).")
    return state


# ---------------------------------------------------------------------------------------------- random generators
def get_rng_state() -> dict[str, Any]:
    """
    The global random generators' states (Python, numpy, torch and CUDA), as ``set_random_seed`` seeds them.

    :return: the states (what ``save`` stores, so that a resumed run continues the streams)
    """
    state: dict[str, Any] = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": th.get_rng_state()}
    if th.cuda.is_available() and th.cuda.is_initialized():
        state["cuda"] = th.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any] | None) -> None:
    """
    Restore :func:`get_rng_state`'s states (the CUDA ones when this machine has as many GPUs).

    :param state: the states; ``None`` or empty: nothing is changed
    """
    if not state:
        return
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    th.set_rng_state(state["torch"])
    if "cuda" in state and th.cuda.is_available() and len(state["cuda"]) == th.cuda.device_count():
        th.cuda.set_rng_state_all(state["cuda"])
