"""Simulator version: a hash of the code that decides simulation results (no Taichi import).

`simulator_version()` = "gran_sim-" + the first 12 hex digits of the SHA-256 over the
abstract syntax trees of `SIM_MODULES` (solver, constitutive models, configuration and its
defaults) with docstrings removed, so editing a comment or a docstring keeps the version
while any change of code or of a default value changes it. Datasets record it in their
manifest ("sim_version"), models in their metadata; `gran_model.model_io.load_model` warns
(or, strict, refuses) when a model was trained on data of another simulator version.
"""

from __future__ import annotations

import ast
import hashlib
import platform
from functools import lru_cache
from pathlib import Path

SIM_MODULES = ("solver.py", "materials.py", "config.py")

# Earlier versions whose simulations this code reproduces bit for bit with their configs
# (the hash is conservative: it changes with any code, also code a default config does not
# run). A version enters only with a check: tests/test_sim_compat.py re-simulates the
# committed preset targets, made by that code, from their own motion and requires equality.
COMPATIBLE_VERSIONS: dict[str, str] = {
    # (gran_sim-d08de9fa2f5c and gran_sim-656a2234978b, pure APIC by default, made the data
    # of the models before the FLIP blend; the blend changes every simulation: not listed.
    # gran_sim-470bb3655d6c and gran_sim-5f1b16b370f9, the FLIP blend with ti.svd by
    # default, made the data of the model before the exact SVD; the exact SVD changes every
    # simulation: not listed. Their simulations are solver.svd = "taichi" here.
    # gran_sim-1156e80d8924, NGF with A = 0.48 by default, made the data of the models before
    # A = 2.4; A changes every NGF simulation: not listed. Its simulations are --set ngf.A=0.48
    # here.)
}


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if (body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                    and isinstance(body[0].value.value, str)):
                node.body = body[1:] or [ast.Pass()]
    return tree


def source_digest(paths: list[Path]) -> str:
    """SHA-256 hex digest over the docstring-free ASTs of the given Python files."""
    h = hashlib.sha256()
    for path in paths:
        tree = _strip_docstrings(ast.parse(path.read_text(encoding="utf-8")))
        h.update(path.name.encode())
        h.update(ast.dump(tree, include_attributes=False).encode())
    return h.hexdigest()


def is_compatible(version: str | None) -> bool:
    """True if data of simulator ``version`` are what this simulator produces: the same
    version or one of :data:`COMPATIBLE_VERSIONS`."""
    return version == simulator_version() or version in COMPATIBLE_VERSIONS


@lru_cache(maxsize=1)
def simulator_version() -> str:
    """Version string of the simulator code in this installation, e.g. 'gran_sim-1a2b3c4d5e6f'."""
    here = Path(__file__).resolve().parent
    return "gran_sim-" + source_digest([here / m for m in SIM_MODULES])[:12]


# CPU features that change the machine code Taichi's LLVM back end emits for the host (and
# with it the rounding of a simulation): vector widths and fused multiply-add
ISA_FLAGS = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512dq", "avx512vl",
             "avx512bw", "amx_tile")


@lru_cache(maxsize=1)
def host_signature() -> str:
    """"<machine>/<CPU model>/<ISA flags>" of this host, e.g. "x86_64/AMD EPYC/avx,avx2,fma".

    A simulation is bitwise reproducible for one configuration and seed on one host kind;
    on a CPU of another family or feature set the same code rounds differently (measured:
    the presets made on the hosts of 15 Dec re-simulate 0.3 mm apart on an AVX2-only AMD
    EPYC, 21 Dec), so bitwise checks compare hosts of the same signature only.
    """
    model, flags = "unknown", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, val = line.partition(":")
            key = key.strip()
            if key == "model name" and model == "unknown":
                model = " ".join(val.split())
            elif key == "flags" and not flags:
                flags = set(val.split())
    except OSError:
        model = platform.processor() or "unknown"
    isa = ",".join(f for f in ISA_FLAGS if f in flags)
    return f"{platform.machine()}/{model}/{isa}"
