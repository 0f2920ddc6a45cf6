"""Simulator version hash: stable, blind to docstrings/comments, sensitive to code; recorded
in dataset manifests; models trained on another simulator version are warned about or
refused."""

import json

import pytest

from gran_sim.version import simulator_version, source_digest


def test_version_format_and_stability():
    v = simulator_version()
    assert v.startswith("gran_sim-") and len(v) == len("gran_sim-") + 12
    assert simulator_version() == v


def test_digest_ignores_docstrings_and_comments_not_code(tmp_path):
    a = tmp_path / "m.py"
    a.write_text('"""Doc."""\n\ndef f(x):\n    """One."""\n    return x + 1  # c\n')
    base = source_digest([a])
    a.write_text('"""Other doc."""\n\ndef f(x):\n    """Two."""\n    # note\n    return x + 1\n')
    assert source_digest([a]) == base
    a.write_text('"""Doc."""\n\ndef f(x):\n    return x + 2\n')
    assert source_digest([a]) != base


def test_manifest_records_and_checks_sim_version(tmp_path):
    from gran_sim.config import SimConfig
    from gran_sim.dataset import check_compatible, write_manifest
    cfg = SimConfig()
    write_manifest(tmp_path, "small", cfg, [], "test")
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["sim_version"] == simulator_version()
    check_compatible(tmp_path, cfg, "small")  # same simulator: resumable
    manifest["sim_version"] = "gran_sim-000000000000"
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="gran_sim-000000000000"):
        check_compatible(tmp_path, cfg, "small")


def test_model_sim_version_check(tmp_path):
    model_io = pytest.importorskip("gran_model.model_io")
    cur = simulator_version()
    assert model_io.check_sim_version({"model_id": "m", "sim_version": cur}) is None
    assert model_io.check_sim_version({"model_id": "m", "sim_version": None}) is None
    other = {"model_id": "m", "sim_version": "gran_sim-000000000000"}
    with pytest.warns(UserWarning, match="gran_sim-000000000000"):
        model_io.check_sim_version(other)
    with pytest.raises(model_io.ModelLoadError, match="another simulator"):
        model_io.check_sim_version(other, strict=True)
    with pytest.warns(UserWarning, match="no simulator version"):
        model_io.check_sim_version({"model_id": "old"})
    (tmp_path / "manifest.json").write_text(json.dumps({"sim_version": cur}))
    assert model_io._dataset_sim_version({"directory": str(tmp_path)}) == cur
    assert model_io._dataset_sim_version({"sim_version": "x"}) == "x"
    assert model_io._dataset_sim_version(None) is None


def test_version_covers_the_flip_transfer(tmp_path):
    """The FLIP blend (solver.flip_ratio, config.py; its kernel code, solver.py) is in the
    hashed modules: changing its code changes the version."""
    from pathlib import Path

    import gran_sim.version as version
    here = Path(version.__file__).resolve().parent
    files = [here / m for m in version.SIM_MODULES]
    assert version.simulator_version() == "gran_sim-" + source_digest(files)[:12]
    solver = (here / "solver.py").read_text()
    assert "flip_ratio" in (here / "config.py").read_text()
    assert solver.count("self.flip * (self.v[b, p] + dv_flip)") == 1
    changed = tmp_path / "solver.py"
    changed.write_text(solver.replace("self.flip * (self.v[b, p] + dv_flip)",
                                      "self.flip * (self.v[b, p] + 0.5 * dv_flip)"))
    other = [changed if f.name == "solver.py" else f for f in files]
    assert source_digest(other) != source_digest(files)


def test_host_signature_names_machine_cpu_and_isa(monkeypatch, tmp_path):
    """host_signature() = "<machine>/<CPU model>/<ISA flags that change codegen>"; targets
    record it, so that bitwise checks compare hosts of one kind (tests/test_sim_compat.py)."""
    import platform

    import gran_sim.version as version
    sig = version.host_signature()
    machine, model, isa = sig.split("/")
    assert machine == platform.machine() and model
    assert all(f in version.ISA_FLAGS for f in isa.split(",") if f)
    version.host_signature.cache_clear()
    fake = tmp_path / "cpuinfo"
    fake.write_text("model name\t: Test  CPU  9000\nflags\t\t: fpu avx2 sse4_2 avx512f xyz\n"
                    "model name\t: second core\nflags\t\t: fpu\n")
    real_path = version.Path
    monkeypatch.setattr(version, "Path", lambda p: fake if p == "/proc/cpuinfo" else real_path(p))
    try:
        expected = f"{platform.machine()}/Test CPU 9000/sse4_2,avx2,avx512f"
        assert version.host_signature() == expected
    finally:
        version.host_signature.cache_clear()
