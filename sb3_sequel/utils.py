"""Small helpers shared by the package: atomic file writes and argument checks."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterable
from typing import Any

import numpy as np


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a crash leaves either the old file or the new one, never a torn file.

    The bytes go to a temporary file in the same directory, which is flushed and fsynced, then renamed over
    ``path``; the directory is fsynced too so that the rename itself survives a power cut.
    """
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    dir_fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n").encode())


def check_choice(name: str, value: Any, allowed: Iterable[Any]) -> None:
    allowed = list(allowed)
    if value not in allowed:
        raise ValueError(f"{name} must be one of {allowed}, got {value!r}")


def check_bool(name: str, value: Any, allow_none: bool = False) -> None:
    """Raise ValueError naming ``name`` unless ``value`` is True or False (or None with ``allow_none``): a string such
    as ``"false"`` from a YAML file must not switch a flag on by being truthy."""
    if isinstance(value, (bool, np.bool_)) or (allow_none and value is None):
        return
    allowed = "True, False or None" if allow_none else "True or False"
    raise ValueError(f"{name} must be {allowed}, got {value!r}")


def check_range(
    name: str,
    value: Any,
    low: float | None = None,
    high: float | None = None,
    *,
    low_inclusive: bool = True,
    high_inclusive: bool = True,
    integer: bool = False,
    finite: bool = False,
) -> None:
    """Raise ValueError naming ``name`` unless ``low <= value <= high`` (bounds optional, strictness selectable);
    ``finite`` refuses infinities too (an unbounded side admits them otherwise)."""
    kind = "an integer" if integer else "a number"
    if isinstance(value, (np.integer, np.floating)):
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (integer and not float(value).is_integer()):
        raise ValueError(f"{name} must be {kind}, got {value!r}")
    if value != value:  # NaN
        raise ValueError(f"{name} must be {kind}, got NaN")
    if finite and value in (float("inf"), float("-inf")):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    bad = False
    if low is not None:
        bad |= value < low if low_inclusive else value <= low
    if high is not None:
        bad |= value > high if high_inclusive else value >= high
    if bad:
        lo = "-inf" if low is None else f"{low}"
        hi = "inf" if high is None else f"{high}"
        lb = "[" if low_inclusive and low is not None else "("
        hb = "]" if high_inclusive and high is not None else ")"
        raise ValueError(f"{name} must be in {lb}{lo}, {hi}{hb}, got {value!r}")


def check_int(name: str, value: Any, low: int, high: int | None = None) -> int:
    """``value`` as an ``int``; ValueError naming ``name`` unless it is an integer (numpy's, or a float without a
    fraction) in ``[low, high]``."""
    if isinstance(value, np.integer):
        value = int(value)
    check_range(name, value, low, high, integer=True)
    return int(value)


def check_sizes(name: str, value: Any) -> tuple[int, ...]:
    """``value`` as a tuple of layer widths; ValueError naming ``name`` unless it is a non-empty list of positive
    integers (``int()`` of each item: ``[64.0, "32"]`` is read as ``(64, 32)``)."""
    try:
        sizes = tuple(int(h) for h in value)
    except (TypeError, ValueError, OverflowError) as exc:  # not iterable, not numbers, inf
        raise ValueError(f"{name} must be a non-empty list of positive widths, got {value!r}") from exc
    if len(sizes) == 0 or min(sizes) < 1:
        raise ValueError(f"{name} must be a non-empty list of positive widths, got {value!r}")
    return sizes


def resolve_device(device: Any, name: str = "device") -> Any:
    """The ``torch.device`` that ``device`` names, checked to be usable on this machine; raises ValueError otherwise.

    ``"auto"`` picks the first CUDA GPU when one is usable, else the CPU (as SB3). A CUDA or MPS device is refused
    with a ValueError naming ``name`` and what this machine has, whether torch is a CPU build (which knows no CUDA)
    or a CUDA build without a driver or GPU: torch itself would fail only at the first tensor, with a RuntimeError or
    AssertionError from deep inside.
    """
    import torch

    if isinstance(device, str) and device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        # an int is a GPU index, as a CUDA build of torch reads it (a CPU build has no accelerator to index)
        is_index = isinstance(device, int) and not isinstance(device, bool) and device >= 0
        resolved = torch.device("cuda", device) if is_index else torch.device(device)
    except (RuntimeError, TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a torch device such as 'cpu', 'cuda', 'cuda:1' or 'auto', got {device!r}") from exc
    available = ["cpu"]
    if torch.cuda.is_available():
        available += ["cuda"] + [f"cuda:{i}" for i in range(torch.cuda.device_count())]
    if torch.backends.mps.is_available():
        available.append("mps")
    if resolved.type == "cuda":
        if not torch.cuda.is_available():
            why = "this torch is a CPU build" if torch.version.cuda is None else "no NVIDIA driver or GPU is usable"
            raise ValueError(f"{name} {device!r} is not usable: {why}; available: {', '.join(available)}")
        if resolved.index is not None and resolved.index >= torch.cuda.device_count():
            raise ValueError(
                f"{name} {device!r} is not usable: this machine has {torch.cuda.device_count()} CUDA GPU(s); "
                f"available: {', '.join(available)}"
            )
    elif resolved.type == "mps" and "mps" not in available:
        raise ValueError(f"{name} {device!r} is not usable: MPS is not available; available: {', '.join(available)}")
    elif resolved.type not in ("cpu", "cuda", "mps"):
        raise ValueError(f"{name} {device!r} is not supported: use one of {', '.join(available)}")
    return resolved


def _numpy_globals() -> list[Any]:
    """The numpy names a pickled array needs (array rebuild, dtype and its classes, scalars): data, no code."""
    import numpy as np

    try:
        from numpy._core import multiarray
    except ImportError:  # numpy < 2
        from numpy.core import multiarray  # type: ignore[no-redef]
    names: list[Any] = [multiarray._reconstruct, multiarray.scalar, np.ndarray, np.dtype]
    dtypes = getattr(np, "dtypes", None)
    if dtypes is not None:
        names += [getattr(dtypes, n) for n in dir(dtypes) if n.endswith("DType") and isinstance(getattr(dtypes, n), type)]
    return names


def safe_torch_load(path: str | os.PathLike, what: str, map_location: Any = "cpu") -> Any:
    """Load a torch file that may come from someone else, without running code from it.

    ``torch.load(weights_only=True)`` with the numpy array types allowed: tensors, containers, numbers, strings and
    numpy arrays load; a pickle that names any other callable (a ``__reduce__`` payload such as ``os.system``) is
    refused with a ValueError naming the file. A truncated or foreign file is a ValueError too.

    :param what: what the file should be, for the error (``"reward model"``, ``"checkpoint state"``, ...)
    """
    import pickle

    import torch

    try:
        with torch.serialization.safe_globals(_numpy_globals()):
            return torch.load(os.fspath(path), map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()
        detail = next((line.strip() for line in first if "GLOBAL" in line or "Unsupported" in line), first[0] if first else "")
        raise ValueError(
            f"{path} is not a readable sb3-sequel {what}: it holds objects other than tensors and arrays (refused, "
            f"nothing from it was run): {detail[:300]}"
        ) from None
    except Exception as exc:  # torch raises many types for truncated zips
        raise ValueError(f"{path} is not a readable sb3-sequel {what} (truncated or corrupted file): {exc}") from None


def checked_npz(path: str | os.PathLike, allowed: Iterable[str] | None = None) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` file, read only after its members were checked: each one is a ``.npy`` whose
    uncompressed size is exactly what its header says (so a deflated member cannot expand beyond its declared shape),
    none holds Python objects, and, with ``allowed``, no member has another name. A file that fails a check is a
    ValueError naming the file and the member; nothing of it is read into memory first.
    """
    import zipfile

    path = os.fspath(path)
    names = None if allowed is None else set(allowed)
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise ValueError(f"{path} is not a readable .npz archive (truncated or corrupted: {exc})") from None
    with archive:
        for info in archive.infolist():
            key = info.filename[:-4] if info.filename.endswith(".npy") else None
            if key is None or (names is not None and key not in names):
                known = "" if names is None else f" (known: {', '.join(sorted(names))})"
                raise ValueError(f"{path}: unknown member {info.filename[:80]!r}{known}; refusing to read the file")
            try:
                with archive.open(info) as f:
                    version = np.lib.format.read_magic(f)
                    fmt = np.lib.format
                    shape, _, dtype = (fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0)(f)
                    header = f.tell()
            except Exception as exc:  # a damaged header: zipfile, zlib and numpy raise many types
                why = f"is not a .npy array (truncated or corrupted: {exc})"
                raise ValueError(f"{path}: member {info.filename!r} {why}") from None
            if dtype.hasobject:
                raise ValueError(f"{path}: member {info.filename!r} holds Python objects; refusing to read it")
            expected = header + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
            if info.file_size != expected:
                raise ValueError(f"{path}: member {info.filename!r} holds {info.file_size} bytes where its header "
                                 f"({dtype}, shape {shape}) says {expected}; refusing to read it")  # fmt: skip
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except Exception as exc:  # zipfile, zlib and numpy raise many types for damaged archives
        raise ValueError(f"{path} is not a readable .npz archive (truncated or corrupted): {exc}") from exc


def named_settings(init: Any) -> Any:
    """Decorate an ``__init__`` so that a misspelled keyword argument is a TypeError that names it and the setting
    meant ("did you mean 'tau'?"), as the CLI and the YAML checks say, instead of Python's bare message."""
    import difflib
    import functools
    import inspect

    parameters = inspect.signature(init).parameters
    names = [name for name in parameters if name != "self"]
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values())

    @functools.wraps(init)
    def checked(self: Any, *args: Any, **kwargs: Any) -> Any:
        unknown = [key for key in kwargs if key not in parameters]
        if unknown and not takes_any:
            close = difflib.get_close_matches(unknown[0], names, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise TypeError(f"{type(self).__name__} has no setting {unknown[0]!r}{hint}")
        return init(self, *args, **kwargs)

    return checked
