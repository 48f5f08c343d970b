"""A contact model as a self-contained bundle of bytes, to evaluate in another process.

A contact node publishes the bundle of what it serves (latched, as ``robot_state_publisher``
publishes ``robot_description``); a client checks it and builds the same backend in its
own process, so that an integrator's thousands of force evaluations cost no round trip.

The bundle holds the backend name, the server's effective configuration (JSON), the hash
of what determines the model (:func:`determining_hash`) and the model's files:

- a surrogate: ``model.json`` and ``<family>.npz`` of its model directory;
- the EF model: the user's mesh files, if any (the built-in implant is the configuration).

:func:`verify` recomputes every SHA-256, :func:`build_backend` also refuses a bundle made
for another configuration than the client's own, then builds the backend from the
bundle's bytes alone. The same files give the same arrays and so, through the same code,
answers bit-identical to the server's.
"""

from __future__ import annotations

import hashlib
import json
import tempfile
from dataclasses import dataclass
from pathlib import Path

from .config import Config, load_config
from .errors import KneeContactError

MESH_KEYS = ("femoral_mesh", "tibial_mesh")


class ModelBundleError(KneeContactError):
    """A model bundle is damaged, incomplete, or made for another configuration."""


@dataclass(frozen=True)
class ModelFile:
    name: str
    data: bytes
    sha256: str


@dataclass(frozen=True)
class ModelBundle:
    backend: str
    config_json: str
    config_hash: str
    files: tuple[ModelFile, ...]
    sha256: str

    @property
    def size(self) -> int:
        """Bytes of file data."""
        return sum(len(f.data) for f in self.files)


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def determining_sections(backend: str) -> tuple[str, ...]:
    """Configuration sections that determine a backend's answers."""
    return ("geometry", "contact") if backend == "ef" else ("geometry", "contact", "surrogate")


def determining_dict(cfg: Config, backend: str) -> dict:
    """The sections that determine ``backend``, each user mesh's path replaced by the
    SHA-256 of its bytes (the same mesh elsewhere is the same model)."""
    d = cfg.to_dict()
    d = {k: d[k] for k in determining_sections(backend)}
    for key in MESH_KEYS:
        p = d["geometry"].get(key)
        if p:
            try:
                d["geometry"][key] = "sha256:" + _sha(cfg.resolve_path(p).read_bytes())
            except OSError as e:
                raise ModelBundleError(f"cannot read geometry.{key} {p}: {e.strerror or e}") from None
    return d


def determining_hash(cfg: Config, backend: str) -> str:
    """SHA-256 of :func:`determining_dict`."""
    return _sha(json.dumps(determining_dict(cfg, backend), sort_keys=True).encode())


def digest(backend: str, config_json: str, config_hash: str, files: tuple[ModelFile, ...]) -> str:
    """The bundle's SHA-256: backend, configuration, its hash, and every file's name and bytes."""
    h = hashlib.sha256()
    for part in (backend, config_json, config_hash):
        b = part.encode()
        h.update(len(b).to_bytes(8, "little") + b)
    for f in files:
        n = f.name.encode()
        h.update(len(n).to_bytes(8, "little") + n + len(f.data).to_bytes(8, "little") + f.data)
    return h.hexdigest()


def make_bundle(cfg: Config, backend: str, model_dir: str | Path | None = None) -> ModelBundle:
    """The bundle of what a contact node serving ``backend`` with ``cfg`` answers from."""
    files: list[ModelFile] = []
    if backend == "ef":
        for key in MESH_KEYS:
            p = getattr(cfg.geometry, key)
            if p:
                path = cfg.resolve_path(p)
                data = path.read_bytes()
                files.append(ModelFile(f"{key}{path.suffix}", data, _sha(data)))
    else:
        from .surrogate.model import read_metadata

        if not model_dir:
            raise ModelBundleError(f"backend '{backend}' needs a surrogate model directory")
        model_dir = Path(model_dir)
        meta = read_metadata(model_dir)
        entry = meta["files"].get(backend)
        if not isinstance(entry, dict) or not isinstance(entry.get("file"), str):
            raise ModelBundleError(f"model.json in '{model_dir}' lists no '{backend}' file")
        for name in ("model.json", Path(entry["file"]).name):
            data = (model_dir / name).read_bytes()
            files.append(ModelFile(name, data, _sha(data)))
    cfg_json = json.dumps(cfg.to_dict())  # key order kept: the EF sums its regions in that order
    chash = determining_hash(cfg, backend)
    ft = tuple(files)
    return ModelBundle(backend, cfg_json, chash, ft, digest(backend, cfg_json, chash, ft))


def verify(b: ModelBundle) -> None:
    """Every file's SHA-256 and the bundle's own; raises ModelBundleError naming what differs."""
    from .backends import BACKENDS

    if b.backend not in BACKENDS:
        raise ModelBundleError(f"model bundle for unknown backend '{b.backend}': expected one of "
                               f"{', '.join(BACKENDS)}")
    for f in b.files:
        got = _sha(f.data)
        if got != f.sha256:
            raise ModelBundleError(f"model file '{f.name}' ({len(f.data)} bytes) has SHA-256 {got[:12]}, "
                                   f"the bundle says {f.sha256[:12]}: truncated or corrupted")
    got = digest(b.backend, b.config_json, b.config_hash, b.files)
    if got != b.sha256:
        raise ModelBundleError(f"model bundle SHA-256 is {got[:12]}, the bundle says {b.sha256[:12]}: "
                               "damaged in transit")


def _differing_section(b: ModelBundle, theirs: dict, mine: dict) -> str:
    """The first determining section in which the bundle's configuration differs from ours."""
    theirs = {k: dict(v) if isinstance(v, dict) else v for k, v in theirs.items()}
    shas = {f.name.split(".")[0]: f.sha256 for f in b.files}
    for key in MESH_KEYS:
        if isinstance(theirs.get("geometry"), dict) and theirs["geometry"].get(key) and key in shas:
            theirs["geometry"][key] = "sha256:" + shas[key]
    for s in mine:
        if theirs.get(s) != mine[s]:
            return s
    return "geometry"  # the mesh bytes of a surrogate's configuration, which it does not carry


def build_backend(b: ModelBundle, cfg: Config, workdir: str | Path | None = None):
    """Check ``b`` and build its backend in this process, for a client configured with
    ``cfg``: refused unless the bundle's determining hash equals the client's own.

    The model is built from the bundle's bytes alone (files written to ``workdir``, a
    temporary directory by default), never from the client's files. Returns a dynamics
    backend (:class:`~knee_contact.dynamics.EFBackend` or ``SurrogateBackend``).
    """
    from .backends import make_backend

    verify(b)
    mine_d = determining_dict(cfg, b.backend)
    mine = _sha(json.dumps(mine_d, sort_keys=True).encode())
    try:
        theirs = json.loads(b.config_json)
    except json.JSONDecodeError as e:
        raise ModelBundleError(f"model bundle configuration is not JSON: {e}") from None
    if not isinstance(theirs, dict):
        raise ModelBundleError("model bundle configuration is not a mapping")
    if mine != b.config_hash:
        section = _differing_section(b, theirs, mine_d)
        raise ModelBundleError(f"model for another configuration: its hash is {b.config_hash[:12]}, this "
                               f"node's is {mine[:12]} ({section} differs)")
    d = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="knee_contact_model_"))
    d.mkdir(parents=True, exist_ok=True)
    for f in b.files:
        if Path(f.name).name != f.name or f.name in ("", ".", ".."):
            raise ModelBundleError(f"model file name '{f.name}' is not a plain file name")
        (d / f.name).write_bytes(f.data)
    if b.backend == "ef":
        for key in MESH_KEYS:
            if theirs["geometry"].get(key):
                match = [f.name for f in b.files if f.name.startswith(key)]
                if not match:
                    raise ModelBundleError(f"model bundle lacks the file of geometry.{key}")
                theirs["geometry"][key] = str(d / match[0])
        built = load_config(overrides=theirs)
        if determining_hash(built, "ef") != b.config_hash:
            raise ModelBundleError("model bundle's configuration does not give its own hash")
        return make_backend(built, "ef")
    return make_backend(cfg, b.backend, d)
