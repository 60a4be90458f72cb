"""What a policy artefact's zip archive may hold, and its seal: checked before torch reads a byte of it.

Standard library only (the runner's import path). Every artefact (TorchScript ``.pt``, ``torch.export``
``.pt2``, AOTInductor package ``.pt2``) is a zip archive with one top-level folder. torch's own loaders trust
their input: ``torch.export.load`` unpickles with ``pickle.loads`` any constant its config calls an opaque
object, falls back to ``torch.load(weights_only=False)`` for sample inputs that the safe unpickler refuses,
and loads (``dlopen``) every shared library it finds under ``data/aotinductor/``, as
``torch._inductor.aoti_load_package`` does. So the runner reads the file's bytes once, and
:func:`open_verified` checks them before any torch loader sees them (the loaders then read those same bytes
from memory, never the path again):

1. **Pinned digest** (optional for TorchScript and ``torch.export``, required for AOTInductor packages,
   whose ``.so`` is native code): the SHA-256 of the whole file must equal the ``sha256`` the caller pins,
   the digest the export wrote beside the artefact in ``<artefact>.sha256`` (``sha256sum`` format) on the
   machine that built it. This is the check that holds against a crafted file: everything inside an
   artefact, including its seal, can be rewritten by whoever writes the file, a digest kept elsewhere
   cannot.
2. **Archive structure**: a readable zip no larger than :data:`MAX_ARCHIVE_BYTES` (unpacked as well), one
   top-level folder, no absolute or ``..`` member names, no repeated names, every member's CRC-32.
3. **Kind and members**: the kind follows from the members (an AOTInductor package holds
   ``data/aotinductor/``), must be the one the file name implies (``.pt``: TorchScript only), and every
   member must be one the kind's writer produces (:data:`MEMBER_PATTERNS`); no member anywhere may be a
   native library (ELF, Mach-O or PE magic) unless the kind is AOTInductor. A ``torch.export`` archive's
   payload configs must declare every weight and constant a plain tensor (``use_pickle: false``, no custom
   or opaque object).
4. **Seal**: the member ``extra/meped_rl_integrity.json`` holds :func:`members_digest`, one SHA-256 over
   the name and bytes of every other member (the metadata, the weights, the program's code): an edit of
   any of them made without re-running the export, such as changed joint ranges in the metadata, is
   refused. :func:`seal` writes it, after torch has written the archive.

``ArtefactError`` (``meped_rl.export.metadata``) names the file and the failed check.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path

from meped_rl.export.metadata import METADATA_FILE, ArtefactError

SEAL_FILE = "meped_rl_integrity.json"
SEAL_MEMBER = f"extra/{SEAL_FILE}"
METADATA_MEMBER = f"extra/{METADATA_FILE}"
SEAL_ALGORITHM = "sha256/members-v1"
#: **[choose]** 256 MiB: the default DNN-CPG's artefacts are 60-200 kB, an AOTInductor package about 1 MB;
#: a bound on the file and on its unpacked members keeps a crafted archive from exhausting memory.
MAX_ARCHIVE_BYTES = 256 * 2**20
AOTI_DIR = "data/aotinductor/"
_COMMON = (r"byteorder", r"\.data/serialization_id", r"\.data/version", re.escape(METADATA_MEMBER),
           re.escape(SEAL_MEMBER))  # fmt: skip
#: The members (relative to the archive's folder) each kind's writer produces with this torch.
MEMBER_PATTERNS: dict[str, re.Pattern[str]] = {
    "torchscript": re.compile("|".join(
        (*_COMMON, r"data\.pkl", r"constants\.pkl", r"version", r"data/\d+",
         r"code/__torch__/[A-Za-z0-9_/]+\.py(\.debug_pkl)?"))),  # fmt: skip
    "torch.export": re.compile("|".join(
        (*_COMMON, r"archive_format", r"archive_version", r"models/model\.json", r"data/sample_inputs/model\.pt",
         r"data/weights/weight_\d+", r"data/weights/model_weights_config\.json", r"data/constants/tensor_\d+",
         r"data/constants/model_constants_config\.json"))),  # fmt: skip
    "aotinductor": re.compile("|".join(
        (*_COMMON, r"archive_format", r"archive_version", r"data/aotinductor/model/[A-Za-z0-9_.-]+",
         r"data/constants/[A-Za-z0-9_.-]+", r"data/weights/[A-Za-z0-9_.-]+"))),  # fmt: skip
}
_NATIVE_MAGIC = (b"\x7fELF", b"MZ", b"\xcf\xfa\xed\xfe", b"\xce\xfa\xed\xfe", b"\xca\xfe\xba\xbe")
_PAYLOAD_CONFIGS = {"data/weights/model_weights_config.json": "weight_",
                    "data/constants/model_constants_config.json": "tensor_"}  # fmt: skip


@dataclass(frozen=True)
class VerifiedArchive:
    """An artefact's bytes that passed :func:`open_verified`: ``kind``, ``data`` (the file's bytes, what the
    torch loader is given), ``sha256`` (of ``data``) and ``root`` (the archive's top-level folder)."""

    kind: str
    data: bytes
    sha256: str
    root: str

    def read(self, member: str) -> bytes:
        """The bytes of ``member`` (relative to :attr:`root`)."""
        with zipfile.ZipFile(io.BytesIO(self.data)) as archive:
            return archive.read(f"{self.root}/{member}")


def file_sha256(data: bytes) -> str:
    """The SHA-256 of ``data`` as 64 lowercase hex digits (what ``sha256sum`` prints and a pin holds)."""
    return hashlib.sha256(data).hexdigest()


def members_digest(archive: zipfile.ZipFile, root: str) -> str:
    """SHA-256 over ``name NUL sha256(bytes) LF`` of every member except the seal, in name order (names
    relative to ``root``, so renaming the file or its folder keeps the digest)."""
    h = hashlib.sha256()
    for info in sorted(archive.infolist(), key=lambda i: i.filename):
        name = info.filename[len(root) + 1:]
        if name != SEAL_MEMBER:
            h.update(name.encode() + b"\0" + hashlib.sha256(archive.read(info)).hexdigest().encode() + b"\n")
    return h.hexdigest()


def _root(names: list[str], source: str) -> str:
    roots = {n.split("/", 1)[0] for n in names}
    if len(roots) != 1 or any("/" not in n for n in names):
        raise ArtefactError(f"{source}: not a policy artefact: its archive must hold one top-level folder, "
                            f"has {sorted(roots)[:5]}")  # fmt: skip
    return roots.pop()


def seal(path: str | Path) -> str:
    """Append the seal member to the archive torch wrote at ``path``; returns the file's SHA-256 (what a
    caller pins). ``ArtefactError`` if the archive already holds a seal."""
    p = Path(path)
    with zipfile.ZipFile(p) as archive:
        root = _root(archive.namelist(), str(p))
        if f"{root}/{SEAL_MEMBER}" in archive.namelist():
            raise ArtefactError(f"{p}: already sealed")
        digest = members_digest(archive, root)
    with zipfile.ZipFile(p, "a") as archive:
        archive.writestr(f"{root}/{SEAL_MEMBER}", json.dumps({"algorithm": SEAL_ALGORITHM, "digest": digest}))
    return file_sha256(p.read_bytes())


def write_digest_file(path: str | Path, sha256: str) -> Path:
    """``<path>.sha256`` in ``sha256sum`` format (``sha256sum -c`` checks it)."""
    out = Path(f"{path}.sha256")
    out.write_text(f"{sha256}  {Path(path).name}\n")
    return out


def read_digest_file(path: str | Path) -> str:
    """The digest of a ``<artefact>.sha256`` file written by :func:`write_digest_file`."""
    text = Path(path).read_text().split()
    if not text or not re.fullmatch(r"[0-9a-f]{64}", text[0]):
        raise ArtefactError(f"{path}: not a sha256sum line (64 lowercase hex digits, then the file name)")
    return text[0]


def _check_members(archive: zipfile.ZipFile, root: str, kind: str, source: str) -> None:
    pattern = MEMBER_PATTERNS[kind]
    for info in archive.infolist():
        name = info.filename[len(root) + 1:]
        if not pattern.fullmatch(name):
            raise ArtefactError(f"{source}: archive member {name!r} is not one a {kind} artefact holds: refused "
                                "before loading (a crafted or foreign file)")  # fmt: skip
        if kind != "aotinductor" and not info.is_dir():
            with archive.open(info) as f:
                head = f.read(4)
            if head.startswith(_NATIVE_MAGIC):
                raise ArtefactError(f"{source}: archive member {name!r} is a native library; a {kind} artefact "
                                    "holds none: refused before loading")  # fmt: skip
    if kind != "torch.export":
        return
    for member, prefix in _PAYLOAD_CONFIGS.items():
        try:
            config = json.loads(archive.read(f"{root}/{member}"))["config"]
            plain = all(isinstance(e, dict) and e.get("use_pickle") is False
                        and re.fullmatch(re.escape(prefix) + r"\d+", str(e.get("path_name"))) for e in config.values())
        except (KeyError, ValueError, AttributeError, TypeError):
            plain = False
        if not plain:
            raise ArtefactError(f"{source}: {member} is missing or declares a pickled or custom object; a policy "
                                "artefact holds plain tensors only: refused before loading")  # fmt: skip


def _check_seal(archive: zipfile.ZipFile, root: str, source: str) -> None:
    try:
        sealed = json.loads(archive.read(f"{root}/{SEAL_MEMBER}"))
        algorithm, digest = sealed["algorithm"], sealed["digest"]
    except KeyError:
        raise ArtefactError(f"{source}: no {SEAL_MEMBER}: not sealed by meped_rl's export (re-export it with "
                            "recipes/export.py)") from None  # fmt: skip
    except (ValueError, TypeError) as e:
        raise ArtefactError(f"{source}: {SEAL_MEMBER} is unreadable ({e})") from None
    if algorithm != SEAL_ALGORITHM:
        raise ArtefactError(f"{source}: seal algorithm {algorithm!r}; this runner checks {SEAL_ALGORITHM!r}")
    actual = members_digest(archive, root)
    if actual != digest:
        raise ArtefactError(f"{source}: the archive's members (metadata, weights or program) hash to {actual}, "
                            f"its seal says {digest}: the file was edited after its export")  # fmt: skip


def expected_kind(path: Path) -> tuple[str, ...]:
    """The kinds a file name admits: ``.pt2`` a ``torch.export`` program or an AOTInductor package,
    anything else TorchScript."""
    return ("torch.export", "aotinductor") if path.suffix == ".pt2" else ("torchscript",)


def open_verified(path: str | Path, sha256: str | None = None) -> VerifiedArchive:
    """Read ``path`` once and run checks 1-4 of the module docstring on its bytes; ``ArtefactError``
    naming the file and the failed check. ``sha256`` pins the file's digest (required for AOTInductor)."""
    p = Path(path)
    source = str(p)
    if sha256 is not None and not (isinstance(sha256, str) and re.fullmatch(r"[0-9a-f]{64}", sha256)):
        raise ValueError(f"sha256 must be 64 lowercase hex digits (the artefact's .sha256 file), got {sha256!r}")
    size = p.stat().st_size
    if size > MAX_ARCHIVE_BYTES:
        raise ArtefactError(f"{source}: {size} bytes, more than a policy artefact's {MAX_ARCHIVE_BYTES}")
    data = p.read_bytes()
    digest = file_sha256(data)
    if sha256 is not None and digest != sha256:
        raise ArtefactError(f"{source}: the file's SHA-256 is {digest}, the pinned digest {sha256}: it is not the "
                            "artefact that was exported (refused before reading it)")  # fmt: skip
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
        infos = archive.infolist()
    except (zipfile.BadZipFile, EOFError, ValueError, OSError) as e:
        raise ArtefactError(f"{source}: cannot load as a policy artefact ({type(e).__name__}: {e}); the file is "
                            "truncated, corrupt, or not a meped_rl policy") from None  # fmt: skip
    with archive:
        names = [i.filename for i in infos]
        if not names:
            raise ArtefactError(f"{source}: an empty archive, not a policy artefact")
        root = _root(names, source)
        bad = [n for n in names if n.startswith("/") or "\\" in n or ".." in n.split("/")]
        if bad or len(set(names)) != len(names):
            raise ArtefactError(f"{source}: archive member names {bad or 'repeat'}: refused before loading")
        if sum(i.file_size for i in infos) > MAX_ARCHIVE_BYTES:
            raise ArtefactError(f"{source}: unpacks to more than a policy artefact's {MAX_ARCHIVE_BYTES} bytes")
        try:
            corrupt = archive.testzip()
        except (zipfile.BadZipFile, EOFError, ValueError, OSError, NotImplementedError) as e:
            raise ArtefactError(f"{source}: cannot load as a policy artefact ({type(e).__name__}: {e}); the file "
                                "is truncated, corrupt, or not a meped_rl policy") from None  # fmt: skip
        if corrupt is not None:
            raise ArtefactError(f"{source}: corrupt: archive member {corrupt!r} fails its CRC-32 check (the file "
                                "changed after it was written); copy or re-export it")  # fmt: skip
        kind = "aotinductor" if any(n[len(root) + 1:].startswith(AOTI_DIR) for n in names) else (
            "torch.export" if f"{root}/models/model.json" in names else "torchscript")
        if kind not in expected_kind(p):
            raise ArtefactError(f"{source}: holds a {kind} program; a file named *{p.suffix or '(no suffix)'} "
                                f"must be {' or '.join(expected_kind(p))}: refused before loading")  # fmt: skip
        if kind == "aotinductor" and sha256 is None:
            raise ArtefactError(
                f"{source}: an AOTInductor package runs native code when loaded: load it with "
                "load_policy(path, sha256=...), the digest its export wrote in "
                f"{p.name}.sha256 on the machine that compiled it (check it there, not beside this file)"
            )
        _check_members(archive, root, kind, source)
        _check_seal(archive, root, source)
    return VerifiedArchive(kind, data, digest, root)
