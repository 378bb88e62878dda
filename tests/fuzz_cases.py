"""Hostile inputs for the command line and the file readers, and the contract every outcome must meet.

Used by ``tests/test_fuzz.py`` (a small budget in the suite) and ``scripts/fuzz.py`` (a larger one, with a table).
Each case class writes its input into a folder and runs one command through :func:`treegen.cli.main`; the outcome is

- ``ok``: exit 0, and every output it names (tree files, or the tree files in an output folder) loads back;
- ``refused``: exit 2 with exactly one line on stderr, ``treegen CMD: error: ...`` (or argparse's usage and
  error), and no output tree file left;
- ``crash``: anything else (an exception escaping ``main``, another exit code, a traceback, several lines,
  an output file left by a failed command). The contract is that no case ends here.
"""

from __future__ import annotations

import contextlib
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from hypothesis import strategies as st

import treegen
from treegen.cli import main

NUMBER = st.one_of(
    st.integers(-3, 40).map(str),
    st.floats(allow_nan=True, allow_infinity=True, width=32).map(repr),
    st.sampled_from(["1e308", "-1e308", "1e37", "nan", "inf", "-0", "0x10", "", "abc", "1,5", "２"]),
)


@dataclass
class Outcome:
    kind: str  # "ok", "refused" or "crash"
    detail: str


def run(argv: list[str], outputs: list[Path]) -> Outcome:
    """Run ``treegen argv`` in this process and classify the result against the contract."""
    err, out = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            code = main(argv)
    except SystemExit as exc:  # argparse's own refusal: exit 2, usage and one error line
        code = exc.code
        if code == 2 and "error:" in err.getvalue():
            return Outcome("refused", err.getvalue().strip().splitlines()[-1])
    except BaseException as exc:  # noqa: BLE001 - anything escaping main breaks the contract
        return Outcome("crash", f"{type(exc).__name__}: {exc}"[:300])
    text = err.getvalue()
    lines = [line for line in text.splitlines() if line.strip() and not _is_warning_line(line)]
    # an output folder stands for the tree files in it
    files = [f for p in outputs for f in (sorted(p.glob("*.npz")) if p.is_dir() else [p])]
    if code == 0:
        for path in files:
            if path.exists():
                try:
                    treegen.load(path)
                except Exception as exc:  # noqa: BLE001
                    return Outcome("crash", f"exit 0 but {path.name} does not load: {exc}"[:300])
        return Outcome("ok", "")
    if code == 2 and len(lines) == 1 and lines[0].startswith(f"treegen {argv[0]}: error: ") and "Traceback" not in text:
        left = [p.name for p in files if p.exists()]
        if left:
            return Outcome("crash", f"refused but left {left}")
        return Outcome("refused", lines[0][:300])
    return Outcome("crash", f"exit {code}: {text.strip()[:300]!r}")


def _is_warning_line(line: str) -> bool:
    # Python warnings (file:line: Warning: text, then the source line) are not the error contract's lines
    return "Warning:" in line or line.startswith("  ")


# ------------------------------------------------------------------ case classes
@st.composite
def swc_texts(draw) -> str:
    """SWC files: mostly well-formed lines with hostile fields, ids, parents and radii."""
    n = draw(st.integers(0, 12))
    lines = []
    for i in range(1, n + 1):
        fields = [str(i), "0", "0", "0", str(i), "1", str(i - 1 if i > 1 else -1)]
        for k in draw(st.lists(st.integers(0, 6), max_size=3)):
            fields[k] = draw(NUMBER)
        if draw(st.booleans()) and draw(st.booleans()):
            fields = fields[: draw(st.integers(0, 8))]
        lines.append(" ".join(fields))
    if draw(st.booleans()):
        lines.insert(draw(st.integers(0, len(lines))), draw(st.sampled_from(["# comment", "", "\x00\x01", "ü ö"])))
    return "\n".join(lines) + "\n"


def _tubes() -> tuple[list[list[str]], list[list[str]]]:
    """Two touching cylinders as OBJ vertex and face fields: a mesh of two parts that converts."""
    import trimesh

    a = trimesh.creation.cylinder(radius=0.1, height=1.0, sections=8)
    a.apply_translation([0, 0, 0.5])
    b = trimesh.creation.cylinder(radius=0.05, height=0.6, sections=8)
    b.apply_translation([0.1, 0, 1.2])
    verts = [[repr(float(x)) for x in v] for v in np.concatenate([a.vertices, b.vertices])]
    faces = [[str(int(i) + 1) for i in f] for f in np.concatenate([a.faces, b.faces + len(a.vertices)])]
    return verts, faces


@st.composite
def obj_texts(draw) -> str:
    """OBJ meshes: random triangles, or two tubes that convert, with hostile coordinates and face indices."""
    if draw(st.booleans()):
        verts, faces = _tubes()
        for _ in range(draw(st.integers(0, 2))):  # a few fields made hostile (or none)
            if draw(st.booleans()):
                verts[draw(st.integers(0, len(verts) - 1))][draw(st.integers(0, 2))] = draw(NUMBER)
            else:
                faces[draw(st.integers(0, len(faces) - 1))][draw(st.integers(0, 2))] = str(draw(st.integers(-3, 80)))
    else:
        n = draw(st.integers(0, 8))
        verts = [[draw(NUMBER) if draw(st.integers(0, 9)) == 0 else str(draw(st.floats(-1, 1))) for _ in range(3)]
                 for _ in range(n)]
        faces = [[str(draw(st.integers(-2, n + 2))) for _ in range(3)] for _ in range(draw(st.integers(0, 10)))]
    return "".join(f"v {' '.join(v)}\n" for v in verts) + "".join(f"f {' '.join(f)}\n" for f in faces)


@st.composite
def tree_file_arrays(draw) -> dict:
    """The arrays of a tree file, each perhaps replaced by something hostile."""
    B, N, H, W = 1, draw(st.integers(1, 4)), draw(st.integers(3, 5)), draw(st.integers(3, 5))
    tree = treegen.example_tree(depth=2, children=2, grid=(H, W))
    N = min(N, tree.num_slots)
    arrays = {
        "points": tree.points[:, :N].numpy(), "parent": tree.parent[:, :N].numpy(), "s": tree.s[:, :N].numpy(),
        "mask": tree.mask[:, :N].numpy(), "format": np.array("treegen-tree"), "version": np.array(1),
    }
    bad = draw(st.sampled_from(["none", "nan", "parent", "s", "mask", "dtype", "shape", "drop", "format", "version",
                                "huge"]))
    if bad == "nan":
        arrays["points"] = arrays["points"].copy()
        arrays["points"].flat[draw(st.integers(0, arrays["points"].size - 1))] = draw(
            st.sampled_from([math.nan, math.inf, -math.inf, 1e38]))
    elif bad == "parent":
        arrays["parent"] = arrays["parent"].copy()
        arrays["parent"][0, draw(st.integers(0, N - 1))] = draw(st.integers(-5, N + 5))
    elif bad == "s":
        arrays["s"] = arrays["s"].copy()
        arrays["s"][0, draw(st.integers(0, N - 1))] = draw(st.sampled_from([-0.5, 1.5, math.nan]))
    elif bad == "mask":
        arrays["mask"] = arrays["mask"].astype(np.int8) * draw(st.sampled_from([2, -1]))
    elif bad == "dtype":
        key = draw(st.sampled_from(["points", "parent", "s", "mask"]))
        arrays[key] = arrays[key].astype(draw(st.sampled_from([np.complex64, np.str_, np.int8, np.float16])))
    elif bad == "shape":
        key = draw(st.sampled_from(["points", "parent", "s", "mask"]))
        arrays[key] = arrays[key].reshape(-1)
    elif bad == "drop":
        del arrays[draw(st.sampled_from(sorted(arrays)))]
    elif bad == "format":
        arrays["format"] = np.array(draw(st.sampled_from(["treegen-model", "x", ""])))
    elif bad == "version":
        arrays["version"] = np.array(draw(st.sampled_from([0, 2, -1, 2**40])))
    elif bad == "huge":
        arrays["points"] = arrays["points"] * 1e30
    return arrays


@st.composite
def config_texts(draw) -> str:
    """YAML configs: known keys with hostile values, unknown keys, YAML oddities."""
    values = st.one_of(NUMBER, st.sampled_from(["null", "[]", "{}", "[1, 2]", "[3, 3000000]", "true", "*x", "&x 1",
                                                "!!python/object:os.system ls", "'shrub'", "[[[[1]]]]"]))
    keys = st.sampled_from(["data.species", "data.n", "data.seed", "data.max_branches", "data.folder", "grid",
                            "weights.lambda_m", "registration.rotation", "karcher.iterations", "karcher.tol",
                            "karcher.min_support", "model.n_components", "model.truncation", "samples", "seed",
                            "render", "backend.name", "backend.workers", "nonsense", "data.nonsense"])
    lines = []
    for key, value in draw(st.lists(st.tuples(keys, values), min_size=1, max_size=5)):
        if "." in key:
            top, sub = key.split(".")
            lines.append(f"{top}: {{{sub}: {value}}}")
        else:
            lines.append(f"{key}: {value}")
    return "\n".join(lines) + "\n"


def swc_case(folder: Path, text: str) -> Outcome:
    src, out = folder / "in.swc", folder / "out.npz"
    src.write_text(text, encoding="utf-8", errors="surrogateescape")
    return run(["convert", str(src), "--grid", "4", "4", "--out", str(out)], [out])


def obj_case(folder: Path, text: str) -> Outcome:
    src, out = folder / "in.obj", folder / "out.npz"
    src.write_text(text)
    return run(["convert", str(src), "--parts", "--grid", "4", "4", "--out", str(out)], [out])


def tree_file_case(folder: Path, arrays: dict) -> Outcome:
    src, out = folder / "in.npz", folder / "out.ply"
    np.savez_compressed(src, **arrays)
    info = run(["info", str(src)], [])
    if info.kind != "ok":
        return info
    return run(["export", str(src), "--out", str(out)], [])


def config_case(folder: Path, text: str) -> Outcome:
    from treegen.pipeline import load_config

    path = folder / "cfg.yaml"
    path.write_text(text)
    try:
        load_config(path)
    except ValueError as exc:
        message = str(exc)
        if message.startswith(str(path)) and "\n" not in message and len(message) < 2000:
            return Outcome("refused", message[:300])
        return Outcome("crash", f"unclear message: {message[:300]!r}")
    except Exception as exc:  # noqa: BLE001
        return Outcome("crash", f"{type(exc).__name__}: {exc}"[:300])
    return Outcome("ok", "")


@st.composite
def argument_lists(draw) -> list[str]:
    """Command lines of the quick commands with hostile option values (TREE, OUT and OUTDIR filled in per case)."""
    value = st.one_of(NUMBER, st.sampled_from(["TREE", "OUT", "-1", "99999999999", "--json", "x.npz", "/", ""]))
    command = draw(st.sampled_from([
        ["info", "TREE"], ["export", "TREE", "--out", "OUT.obj"], ["generate", "--species", "herb", "--out", "OUTDIR"],
        ["geodesic", "TREE", "TREE", "--no-render", "--out", "OUTDIR"], ["render", "TREE", "--out", "OUT.png"],
    ]))
    options = {"info": ["--ground"], "export": ["--index", "--color-by"], "generate": ["-n", "--seed", "--grid",
               "--max-branches"], "geodesic": ["--steps", "--a-index", "--lambda-m"], "render": ["--size", "--columns"]}
    argv = list(command)
    for option in draw(st.lists(st.sampled_from(options[command[0]]), max_size=2)):
        argv += [option] + [draw(value) for _ in range(2 if option in ("--grid", "--size") else 1)]
    return argv


def argument_case(folder: Path, argv: list[str]) -> Outcome:
    tree = treegen.save(folder / "t.npz", treegen.example_tree(depth=2, children=2, grid=(5, 6)))
    fill = {"TREE": str(tree), "OUT.obj": str(folder / "out.obj"), "OUT.png": str(folder / "out.png"),
            "OUTDIR": str(folder / "outdir"), "OUT": str(folder / "out.npz")}
    argv = [fill.get(a, a) for a in argv]
    if argv[0] == "generate" and "-n" not in argv:
        argv += ["-n", "2", "--grid", "5", "5"] if "--grid" not in argv else ["-n", "2"]
    return run(argv, [folder / "out.npz", folder / "outdir"])


CLASSES = {
    "swc file": (swc_texts(), swc_case),
    "mesh file (OBJ)": (obj_texts(), obj_case),
    "tree file": (tree_file_arrays(), tree_file_case),
    "config": (config_texts(), config_case),
    "arguments": (argument_lists(), argument_case),
}
