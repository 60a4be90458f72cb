"""One save/load of a network's weights: one file format, one set of checks, one error vocabulary.

A weights file is ``torch.save`` of a dict, loadable with ``torch.load(weights_only=True)`` (no code runs)::

    {"format": FORMAT, "kind": <network kind: the class name, e.g. "DNNCPG">,
     "config": <the constructor's keyword arguments, plain values>, "state_dict": <the tensors>,
     "metrics": <a dict>, ...<entries the caller adds (``extra``)>}

:func:`save_weights` writes one (atomically, never through a symlink: :func:`write_weights_file`);
:func:`load_weights_file` reads and checks one (:func:`load` also builds the network and loads its tensors).
Older formats a caller still reads are converted on reading (``legacy``: format -> function returning the
payload in this layout).

The errors name the file and, where one is at fault, the entry or the tensor's key:
``FileNotFoundError`` ("no <name> checkpoint at '<path>'") for a missing file or a dangling link, and ``error``
(``ValueError`` or the subclass the caller passes) for everything else: a directory or other non-regular file,
an unreadable (corrupt, truncated) file, archive members that fail their CRC-32 check, not a dict of this format
(or of a legacy one the caller reads), another kind, a missing or mistyped entry, a stored size beyond
:data:`MAX_STORED_SIZE` (checked before anything is allocated), a config the network refuses, tensors that are
non-finite, beyond :data:`MAX_ABS_WEIGHT`, of another floating dtype than the network's, or that do not fit it.

Torch and the standard library only: the torch-only runner imports :mod:`meped_rl.modules` on the robot's host.
Checks that need the robot's model (action bounds inside the actuator ranges) are the callers' (``check``
hooks), e.g. :func:`meped_rl.training.pretrain.read_pretrained`.
"""

from __future__ import annotations

import os
import stat
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

FORMAT = "meped_rl.weights/1"
MAX_STORED_SIZE = 4096  # largest width or count a loaded config may name (the defaults use <= 64)
MAX_STORED_SIZES = 64  # longest list of widths a loaded config may name
#: Largest |value| a loaded floating tensor may hold: trained weights and buffers stay below 100 (the largest are
#: the oscillators' harmonic numbers and the encoders' output spans); beyond this a file is forged or diverged.
MAX_ABS_WEIGHT = 1e6

#: A legacy reader: the payload of an older format, converted to this module's layout (``format`` = FORMAT).
Legacy = Callable[[dict[str, Any]], dict[str, Any]]
#: A per-tensor check: ``(key, stored, own)`` -> why the stored tensor is refused, or ``None``.
TensorCheck = Callable[[str, Tensor, Tensor], str | None]


# ---- writing ---------------------------------------------------------------------------------------------
def path_kind(path: Path) -> str:
    """What the existing ``path`` is, as the end of a sentence: "is a directory", "is a regular file", "is not a
    regular file (a pipe, socket or device)" (a link is followed)."""
    mode = path.stat().st_mode
    if stat.S_ISDIR(mode):
        return "is a directory"
    if stat.S_ISREG(mode):
        return "is a regular file"
    return "is not a regular file (a pipe, socket or device)"


def missing_path(path: Path) -> str:
    """``str(path)!r``, with "(a symlink to the missing ...)" when ``path`` is a dangling link."""
    dangling = f" (a symlink to the missing {os.readlink(path)!r})" if path.is_symlink() else ""
    return f"{str(path)!r}{dangling}"


def check_weights_target(path: str | Path, directory: bool = False,
                         error: type[ValueError] = ValueError) -> Path:
    """``path`` as a place a checkpoint may be written: nothing yet, or a regular file (a directory when
    ``directory``) that the save replaces. ``error`` (``ValueError`` or a subclass) naming the path if it is a
    symlink (a save never writes or deletes through a link: what it names may belong to anyone) or already
    something else (a directory where a file goes, a file where a directory goes, a pipe)."""
    path = Path(path)
    what = "a checkpoint directory" if directory else "a checkpoint file"
    if path.is_symlink():
        raise error(f"{str(path)!r} is a symlink (to {os.readlink(path)!r}): refusing to write {what} through it; "
                    "save to a real path")
    if path.exists() and not (path.is_dir() if directory else path.is_file()):
        raise error(f"{str(path)!r} {path_kind(path)}, not {what}: refusing to replace it")
    return path


def write_weights_file(path: str | Path, payload: dict[str, Any]) -> Path:
    """``torch.save(payload)`` to ``path`` atomically: into ``<path>.tmp`` (created anew, never through a
    link), then renamed over ``path``, so a stop mid-save leaves the previous file or none, never a truncated
    one. ``path`` must pass :func:`check_weights_target`; a stale ``<path>.tmp`` file or link is removed first
    (a link itself, never what it names), anything else there is refused the same way."""
    path = check_weights_target(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    if tmp.is_symlink() or tmp.is_file():
        tmp.unlink()  # a stale partial write (or a link, removed itself: its target is not touched)
    check_weights_target(tmp)
    with open(tmp, "xb") as f:
        try:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        except BaseException:
            tmp.unlink(missing_ok=True)  # what this call created, half written
            raise
    os.replace(tmp, path)
    return path


def save_weights(path: str | Path, network: nn.Module, kind: str, config: Mapping[str, Any],
                 metrics: Mapping[str, Any] | None = None, extra: Mapping[str, Any] | None = None) -> Path:
    """Write ``network``'s weights in the one format (module docstring) by :func:`write_weights_file` (atomic;
    ``ValueError`` if ``path`` is a symlink or a directory): ``kind`` names the network (its class name),
    ``config`` the keyword arguments that rebuild it, ``metrics`` what was measured, ``extra`` further
    top-level entries (what the network runs with); ``extra`` may not replace the format's own entries."""
    own = {"format": FORMAT, "kind": str(kind), "config": dict(config), "state_dict": network.state_dict(),
           "metrics": dict(metrics or {})}
    clash = sorted(set(own) & set(extra or {}))
    if clash:
        raise ValueError(f"extra entries {clash} would replace the weights format's own")
    return write_weights_file(path, {**own, **dict(extra or {})})


# ---- reading ---------------------------------------------------------------------------------------------
def crc_failure(path: Path) -> str | None:
    """The first member of the zip archive ``torch.save`` wrote at ``path`` whose CRC-32 fails (torch's reader
    does not check them: a flipped byte in a tensor loads as a changed weight); ``None`` when every member
    passes or the file is no zip archive (``torch.load`` then says what it is)."""
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError) as err:
        return None if isinstance(err, zipfile.BadZipFile) else f"unreadable archive ({err})"
    return None if bad is None else f"archive member {bad!r} fails its CRC-32 check"


def read_payload(path: str | Path, name: str, error: type[ValueError] = ValueError) -> Any:
    """What ``torch.load(path, weights_only=True)`` returns (no code runs), after the file checks: a symlink is
    followed (reading through it is harmless; only saving refuses links); ``FileNotFoundError`` ("no <name>
    checkpoint at ...") for a missing file or a dangling link, ``error`` naming the file for a directory or
    another non-regular file, an archive member failing its CRC-32 check, or an unreadable file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no {name} checkpoint at {missing_path(path)}")
    if not path.is_file():
        raise error(f"{str(path)!r} {path_kind(path)}, not a {name} checkpoint file")
    corrupt = crc_failure(path)
    if corrupt is not None:
        raise error(f"{str(path)!r} is corrupt: {corrupt} (the file changed after it was saved)")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for a corrupt or foreign file
        raise error(f"{str(path)!r} is not a readable checkpoint ({type(err).__name__}: {err})") from err


def entry(payload: Mapping[str, Any], path: str | Path, key: str, types: type | tuple[type, ...],
          error: type[ValueError] = ValueError) -> Any:
    """``payload[key]`` of the file ``path``, a ``types`` instance (``bool`` is no ``int`` here); ``error``
    naming the file and the entry otherwise."""
    if key not in payload:
        raise error(f"{str(path)!r} lacks the {key!r} entry")
    value = payload[key]
    allowed = types if isinstance(types, tuple) else (types,)
    if (isinstance(value, bool) and bool not in allowed) or not isinstance(value, allowed):
        names = " or ".join("None" if t is type(None) else t.__name__ for t in allowed)
        article = "an" if names[0] in "aeiou" else "a"
        raise error(f"{str(path)!r}: entry {key!r} must be {article} {names}, got {type(value).__name__} "
                    f"{value!r:.80}")
    return value


def sizes_entry(payload: Mapping[str, Any], path: str | Path, key: str,
                error: type[ValueError] = ValueError) -> list[int]:
    """``payload[key]`` of the file ``path``: layer widths, a list of 1 to :data:`MAX_STORED_SIZES` integers in
    ``[1, MAX_STORED_SIZE]``; ``error`` naming the file and the entry otherwise."""
    sizes = entry(payload, path, key, list, error)
    if not 1 <= len(sizes) <= MAX_STORED_SIZES or not all(type(v) is int and 1 <= v <= MAX_STORED_SIZE
                                                           for v in sizes):
        raise error(f"{str(path)!r}: entry {key!r} must list 1 to {MAX_STORED_SIZES} widths in "
                    f"[1, {MAX_STORED_SIZE}], got {sizes!r:.80}")
    return sizes


def size_entry(payload: Mapping[str, Any], path: str | Path, key: str,
               error: type[ValueError] = ValueError) -> int:
    """``payload[key]`` of the file ``path``: one width or count, an integer in ``[1, MAX_STORED_SIZE]``;
    ``error`` naming the file and the entry otherwise."""
    size = entry(payload, path, key, int, error)
    if not 1 <= size <= MAX_STORED_SIZE:
        raise error(f"{str(path)!r}: entry {key!r} must be in [1, {MAX_STORED_SIZE}], got {size!r}")
    return size


def check_stored_sizes(config: Mapping[str, Any], path: str | Path, error: type[ValueError] = ValueError) -> None:
    """``error`` naming the file and the entry if a stored size of ``config`` (an int, or a list of them)
    exceeds :data:`MAX_STORED_SIZE` or a list is longer than :data:`MAX_STORED_SIZES`: checked before the
    network allocates anything."""
    for key, value in config.items():
        sizes = value if isinstance(value, list) else [value]
        if len(sizes) > MAX_STORED_SIZES or any(type(v) is int and v > MAX_STORED_SIZE for v in sizes):
            raise error(f"{str(path)!r}: config entry {key!r} exceeds the size limit {MAX_STORED_SIZE} "
                        f"(at most {MAX_STORED_SIZES} sizes), got {value!r:.80}")


#: How :func:`load` checks a config entry: "size" (:func:`size_entry`), "sizes" (:func:`sizes_entry`) or the
#: types it must have (:func:`entry`).
ConfigSpec = Mapping[str, "str | type | tuple[type, ...]"]


def check_config(config: Mapping[str, Any], path: str | Path, spec: ConfigSpec,
                 error: type[ValueError] = ValueError) -> None:
    """Each entry of ``config`` that ``spec`` names, checked as ``spec`` says (:data:`ConfigSpec`)."""
    for key, how in spec.items():
        if how == "size":
            size_entry(config, path, key, error)
        elif how == "sizes":
            sizes_entry(config, path, key, error)
        else:
            entry(config, path, key, how, error)


def load_weights_file(path: str | Path, kind: str, name: str, legacy: Mapping[str, Legacy] | None = None,
                      error: type[ValueError] = ValueError, hint: str = "") -> dict[str, Any]:
    """The payload saved at ``path`` in the one format (module docstring), of network ``kind``, after the file
    checks of :func:`read_payload` (``name``: what the messages call it, e.g. "behaviour"). A file of an older
    format named in ``legacy`` is converted by its function. Checked: a dict of :data:`FORMAT` (or a legacy
    one), ``kind`` (``hint`` ends that message), ``config`` and ``state_dict`` dicts, ``metrics`` (``{}`` when
    absent) a dict; ``error`` naming the file and the entry otherwise."""
    legacy = dict(legacy or {})
    payload = read_payload(path, name, error)
    found = payload.get("format") if isinstance(payload, dict) else None
    if isinstance(found, str) and found in legacy:
        payload = legacy[found](dict(payload))
    elif not isinstance(payload, dict) or found != FORMAT:
        older = f", or the older {' / '.join(map(repr, legacy))}" if legacy else ""
        has = f"; it has format {found!r}" if isinstance(payload, dict) and "format" in payload else ""
        raise error(f"{str(path)!r} is not a {name} checkpoint (format {FORMAT!r} of kind {kind!r}{older}{has})")
    stored = payload.get("kind")
    if stored != kind:
        raise error(f"{str(path)!r} holds a {stored!r} network, not a {kind!r} ({name}){hint}")
    entry(payload, path, "config", dict, error)
    entry(payload, path, "state_dict", dict, error)
    payload.setdefault("metrics", {})
    entry(payload, path, "metrics", dict, error)
    return payload


def weight_problem(state: Any, max_abs: float = MAX_ABS_WEIGHT) -> tuple[str, str] | None:
    """The first ``(key, why)`` of a state_dict-like mapping (nested mappings joined by ``.``) whose floating
    tensor holds NaN or inf or a value beyond ``max_abs`` in magnitude; ``None`` when every one is fit."""
    if not isinstance(state, dict):
        return None
    for key, value in state.items():
        if isinstance(value, dict):
            inner = weight_problem(value, max_abs)
            if inner is not None:
                return f"{key}.{inner[0]}", inner[1]
        elif isinstance(value, torch.Tensor) and (value.is_floating_point() or value.is_complex()) and value.numel():
            if not bool(torch.isfinite(value).all()):
                return str(key), "holds NaN or inf"
            peak = float(value.abs().max())
            if peak > max_abs:
                return str(key), f"holds |value| {peak!r}, beyond the bound {max_abs!r} of a trained weight"
    return None


def load_state(module: nn.Module, state: Any, path: str | Path, field: str = "state_dict",
               error: type[ValueError] = ValueError, check: TensorCheck | None = None) -> None:
    """``module.load_state_dict(state)``, ``state`` being the entry ``field`` of the file ``path``, after
    checking that every floating tensor is finite and within :data:`MAX_ABS_WEIGHT` (:func:`weight_problem`),
    that none has another dtype than ``module``'s floating tensor of that key (``load_state_dict`` would cast
    it without a word), and ``check(key, stored, own)`` for each of ``module``'s keys with a stored tensor of
    its shape. ``error`` naming the file and the tensor's key otherwise, or what does not fit (a missing,
    unexpected or wrong-shaped tensor: torch's message, on one line)."""
    where = str(path)
    if not isinstance(state, dict):
        raise error(f"{where!r}: entry {field!r} must be a dict of tensors, got {type(state).__name__}")
    problem = weight_problem(state)
    if problem is not None:
        raise error(f"{where!r}: {field}[{problem[0]!r}] {problem[1]}")
    for key, own in module.state_dict().items():
        stored = state.get(key)
        if isinstance(stored, torch.Tensor) and stored.dtype != own.dtype and (
                own.is_floating_point() or own.is_complex()):
            raise error(f"{where!r}: {field}[{key!r}] has dtype {stored.dtype}, the model's is {own.dtype}")
        if check is not None and isinstance(stored, torch.Tensor) and stored.shape == own.shape:
            why = check(key, stored, own)
            if why is not None:
                raise error(f"{where!r}: {field}[{key!r}]{why}")
    try:
        module.load_state_dict(state)
    except (RuntimeError, KeyError, TypeError, ValueError) as err:
        raise error(f"{where!r}: {field} does not fit the model: {' '.join(str(err).split())}") from err


def load(path: str | Path, build: Callable[[dict[str, Any]], nn.Module], kind: str, name: str, *,
         spec: ConfigSpec | None = None, legacy: Mapping[str, Legacy] | None = None,
         error: type[ValueError] = ValueError, hint: str = "", label: str | None = None,
         check_network: Callable[[nn.Module], str | None] | None = None,
         check_tensor: TensorCheck | None = None) -> tuple[nn.Module, dict[str, Any]]:
    """The network saved at ``path`` and the file's payload: :func:`load_weights_file`, then the entries
    ``spec`` names (:func:`check_config`) and the other sizes (:func:`check_stored_sizes`) before ``build(config)``
    allocates anything; ``build``'s ``TypeError`` / ``ValueError`` becomes "stored <label> config is invalid"
    (``label``: the network's name in a sentence, ``kind`` by default); ``check_network(network)`` may refuse
    the built network (its reason follows "the <label>"); the tensors load
    by :func:`load_state` (``check_tensor`` its per-tensor check). Every error names the file (module
    docstring)."""
    payload = load_weights_file(path, kind, name, legacy, error, hint)
    config = payload["config"]
    check_config(config, path, spec or {}, error)
    check_stored_sizes({k: v for k, v in config.items() if k not in (spec or {})}, path, error)
    try:
        network = build(config)
    except (TypeError, ValueError) as err:
        raise error(f"{str(path)!r}: stored {label or kind} config is invalid: {err}") from err
    problem = None if check_network is None else check_network(network)
    if problem is not None:
        raise error(f"{str(path)!r}: the {label or kind} {problem}")
    load_state(network, payload["state_dict"], path, error=error, check=check_tensor)
    return network, payload
