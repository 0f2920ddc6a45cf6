"""Model directory: save and load a LearnedModel.

Layout::

    MODEL_DIR/model.pt        torch state_dict (GNN weights, normalisation buffers, box particles)
    MODEL_DIR/metadata.json   format, model_id, GNN config, PCA basis (mean, W, eigenvalues),
                              normalisation stats, C, dt, particle counts, box particles,
                              training config and result, dataset (manifest hash, episode ids),
                              command line, SHA-256 of model.pt

Loading checks everything it can and raises ModelLoadError naming the problem: missing
directory or file, invalid JSON, wrong format version, missing keys, checksum mismatch
(damaged model.pt), state_dict keys or shapes not matching the configuration.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gran_model.data import file_sha256
from gran_model.features import NormStats
from gran_model.gnn import GNS, GNSConfig
from gran_model.pca import PCABasis
from gran_model.transition import LearnedModel

MODEL_FORMAT = "gran_model.learned_model"
FORMAT_VERSION = 1
WEIGHTS_FILE = "model.pt"
METADATA_FILE = "metadata.json"
REQUIRED_KEYS = ("format", "format_version", "model_id", "gns_config", "pca", "norm_stats",
                 "box_particles", "weights_sha256")


class ModelLoadError(ValueError):
    """A model directory is missing, incomplete, damaged or of another format."""


def compute_model_id(weights_sha256: str, pca: PCABasis, config: GNSConfig) -> str:
    """16 hex digits identifying weights + PCA + architecture."""
    h = hashlib.sha256()
    h.update(weights_sha256.encode())
    h.update(np.ascontiguousarray(pca.mean).tobytes())
    h.update(np.ascontiguousarray(pca.W).tobytes())
    h.update(json.dumps(config.to_dict(), sort_keys=True).encode())
    return h.hexdigest()[:16]


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def save_model(model: LearnedModel, directory: str | Path,
               extra: dict[str, Any] | None = None) -> str:
    """Write model.pt + metadata.json into directory (created if needed).

    Args:
        model: the model to save (any device/dtype; saved as float32 on the CPU).
        directory: model directory.
        extra: more metadata (training config, dataset, command line, metrics, ...).

    Returns:
        The model_id.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to("cpu", copy=True) for k, v in model.state_dict().items()}
    state = {k: v.float() if v.is_floating_point() else v for k, v in state.items()}
    wpath = directory / WEIGHTS_FILE
    tmp = wpath.with_name(wpath.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, wpath)
    weights_sha = file_sha256(wpath)
    model_id = compute_model_id(weights_sha, model.pca, model.config)
    c = model.config
    meta: dict[str, Any] = dict(extra or {})
    meta.update({
        "format": MODEL_FORMAT,
        "format_version": FORMAT_VERSION,
        "model_id": model_id,
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "torch_version": torch.__version__,
        "history": c.history,
        "dt": c.dt,
        "num_modes": c.num_modes,
        "num_particles": model.pca.num_particles,
        "num_box_particles": c.num_box_particles,
        "state_dim": model.state_dim,
        "gns_config": c.to_dict(),
        "pca": model.pca.to_dict(),
        "pca_retained_variance": model.pca.retained_variance(),
        "norm_stats": model.gns.stats().to_dict(),
        "box_particles": model.box_particles.detach().cpu().double().numpy().tolist(),
        "weights_file": WEIGHTS_FILE,
        "weights_sha256": weights_sha,
        "sim_version": _dataset_sim_version(meta.get("dataset")),
    })
    _atomic_write_text(directory / METADATA_FILE, json.dumps(meta, indent=1))
    model.model_id = model_id
    model.metadata = meta
    return model_id


def _dataset_sim_version(info: Any) -> str | None:
    """Simulator version of the training data: info["sim_version"], else the "sim_version"
    of DIR/manifest.json for info["directory"], else None (e.g. synthetic data)."""
    if not isinstance(info, dict):
        return None
    if info.get("sim_version"):
        return str(info["sim_version"])
    if info.get("directory"):
        try:
            manifest = json.loads((Path(info["directory"]) / "manifest.json").read_text())
        except (OSError, ValueError):
            return None
        version = manifest.get("sim_version") if isinstance(manifest, dict) else None
        return str(version) if version else None
    return None


def check_sim_version(meta: dict[str, Any], strict: bool = False) -> str | None:
    """Compare the model's training-data simulator version with the installed gran_sim.

    Returns a message when they differ (a version this simulator reproduces bit for bit,
    gran_sim.version.COMPATIBLE_VERSIONS, is no difference) or the model predates versioning
    (no "sim_version" key), else None; warns (UserWarning) with it, or raises
    ModelLoadError when strict.
    Models trained on unversioned data (sim_version null, e.g. synthetic) and machines
    without gran_sim are not checked.
    """
    try:
        from gran_sim.version import is_compatible, simulator_version
    except ImportError:
        return None
    current = simulator_version()
    if "sim_version" not in meta:
        msg = (f"model {meta.get('model_id')} records no simulator version (trained before "
               f"versioning); this simulator is {current}: retrain on a regenerated dataset")
    elif meta["sim_version"] is None or is_compatible(meta["sim_version"]):
        return None
    else:
        msg = (f"model {meta.get('model_id')} was trained on data of simulator "
               f"{meta['sim_version']}, this simulator is {current}: its predictions refer "
               "to another simulator")
    if strict:
        raise ModelLoadError(msg)
    warnings.warn(msg, UserWarning, stacklevel=3)
    return msg


def read_metadata(directory: str | Path) -> dict[str, Any]:
    """Read and validate metadata.json of a model directory (no weights)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise ModelLoadError(f"model directory {directory} does not exist")
    mpath = directory / METADATA_FILE
    if not mpath.is_file():
        raise ModelLoadError(f"model directory {directory}: {METADATA_FILE} is missing")
    try:
        meta = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelLoadError(f"{mpath}: not valid JSON ({exc})") from exc
    if not isinstance(meta, dict):
        raise ModelLoadError(f"{mpath}: top level must be a JSON object")
    if meta.get("format") != MODEL_FORMAT:
        raise ModelLoadError(f"{mpath}: format must be {MODEL_FORMAT!r}, got "
                             f"{meta.get('format')!r}")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ModelLoadError(f"{mpath}: format_version {meta.get('format_version')!r} is not "
                             f"supported (this code reads version {FORMAT_VERSION})")
    missing = [k for k in REQUIRED_KEYS if k not in meta]
    if missing:
        raise ModelLoadError(f"{mpath}: missing keys {missing}")
    return meta


def load_model(directory: str | Path, device: str | torch.device = "cpu",
               verify_checksum: bool = True, strict_sim_version: bool = False) -> LearnedModel:
    """Load a model directory written by save_model.

    Args:
        directory: model directory.
        device: torch device for the model ("cpu" default; "cuda" only when selected).
        verify_checksum: compare model.pt with the SHA-256 in the metadata.
        strict_sim_version: refuse (ModelLoadError) instead of warn when the model was
            trained on data of another simulator version (see check_sim_version).

    Returns:
        The LearnedModel (eval mode, float32) on `device`.
    """
    directory = Path(directory)
    meta = read_metadata(directory)
    check_sim_version(meta, strict_sim_version)
    wpath = directory / str(meta.get("weights_file", WEIGHTS_FILE))
    if not wpath.is_file():
        raise ModelLoadError(f"model directory {directory}: {wpath.name} is missing")
    if verify_checksum and file_sha256(wpath) != meta["weights_sha256"]:
        raise ModelLoadError(f"{wpath}: SHA-256 does not match metadata.json (file damaged or "
                             f"from another model)")
    try:
        config = GNSConfig.from_dict(meta["gns_config"])
        pca = PCABasis.from_dict(meta["pca"])
        stats = NormStats.from_dict(meta["norm_stats"], num_modes=config.num_modes)
        box_particles = np.asarray(meta["box_particles"], dtype=np.float64)
    except (ValueError, TypeError) as exc:
        raise ModelLoadError(f"{directory / METADATA_FILE}: {exc}") from exc
    for key, value in (("history", config.history), ("num_modes", config.num_modes),
                       ("num_particles", pca.num_particles)):
        if key in meta and meta[key] != value:
            raise ModelLoadError(f"{directory / METADATA_FILE}: {key}={meta[key]} disagrees "
                                 f"with the stored configuration ({value})")
    try:
        gns = GNS(config, stats)
        model = LearnedModel(gns, pca, box_particles, meta, str(meta["model_id"]))
    except ValueError as exc:
        raise ModelLoadError(f"{directory}: inconsistent metadata: {exc}") from exc
    try:
        state = torch.load(wpath, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for damaged files
        raise ModelLoadError(f"{wpath}: cannot be read as a torch state_dict ({exc})") from exc
    if not isinstance(state, dict):
        raise ModelLoadError(f"{wpath}: expected a state_dict, got {type(state).__name__}")
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise ModelLoadError(f"{wpath}: state_dict keys do not match the configuration "
                             f"(missing {missing[:5]}, unexpected {unexpected[:5]})")
    bad = [f"{k}: file {tuple(state[k].shape)} vs config {tuple(v.shape)}"
           for k, v in expected.items() if tuple(state[k].shape) != tuple(v.shape)]
    if bad:
        raise ModelLoadError(f"{wpath}: shape mismatch: {'; '.join(bad[:5])}")
    model.load_state_dict(state)
    model.eval()
    return model.to(device)
