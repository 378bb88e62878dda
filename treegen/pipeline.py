"""End-to-end runs: fit a generative model to a collection, sample from it.

``fit`` reads a YAML config (see ``configs/``), loads or generates the trees,
registers them to their iterative Karcher mean, fits a PCA-Gaussian to the
registered tangent fields and writes a run folder::

    RUN/config.yaml       the config, as run
    RUN/model.npz         the fitted PCAGaussian (no pickle)
    RUN/mean.npz          the Karcher mean tree
    RUN/registered.npz    the input trees registered onto the mean (one common layout)
    RUN/summary.json      energies, template (slots, support, coverage), explained variance, validity
                          and fidelity of samples (KS distances to the training trees), timings
    RUN/previews/         mean.png, modes.png (three modes, -1.5..+1.5 sigma), samples.png
    RUN/tensorboard/      Karcher energy per iteration, explained variance, the previews
    RUN/checkpoint/       the Karcher mean after each iteration: a killed fit resumes from it

Everything but the checkpoints is written into a staging folder inside
``RUN`` and moved into place at the end; ``summary.json`` is removed just
before the move and written after it, so a folder with a summary always
holds the files of one completed run, and a failed re-run leaves the
earlier run as it was.
"""

from __future__ import annotations

import copy
import json
import re
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from ._atomic import atomic_write, check_replaceable, staged_outputs, temp_name
from ._checks import check_grid_limit, check_limit
from .structures import TreeBatch

__all__ = ["DEFAULT_CONFIG", "load_config", "validate_config", "load_trees", "run_fit", "run_sample"]

DEFAULT_CONFIG = {
    "data": {"species": "shrub", "folder": None, "n": 16, "seed": 0, "max_branches": 24},
    "grid": [32, 32],
    "weights": {"lambda_m": 1.0, "lambda_p": 1.0, "lambda_s": 1.0},
    # no local reparameterisation for the template: see docs/template.md
    "registration": {"rotation": "upright", "strategy": "auto", "reparam": False},
    "karcher": {"iterations": 4, "tol": 1e-3, "min_support": 0.1},
    "model": {"n_components": 0.99, "truncation": 3.0, "min_branch_fraction": 0.05, "presence": "sampled"},
    "samples": 8,
    "seed": 0,
    "output": "runs/fit",
    "backend": {"name": "inprocess", "workers": None},
    "render": True,
}

_MODE_TAUS = [-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5]


def _merge(base: dict, extra: dict, where: str, source: str) -> dict:
    out = copy.deepcopy(base)
    for key, value in extra.items():
        if key not in base:
            raise ValueError(f"{source}: unknown key {where}{_brief(key)}; expected one of {sorted(base)}")
        if isinstance(base[key], dict) and base[key] is not None:
            if not isinstance(value, dict):
                raise ValueError(f"{source}: {where}{key} must be a mapping, got {type(value).__name__}")
            out[key] = _merge(base[key], value, f"{where}{key}.", source)
        else:
            out[key] = value
    return out


def _finite_nonnegative(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float)) and 0 <= value < float("inf")


def validate_config(cfg: dict, source: str = "config") -> dict:
    """Fill defaults and check every value; raises ``ValueError`` naming the key.

    ``data.folder`` replaces the default species (``species`` need not be set
    to null) and takes every tree of the folder unless ``data.n`` is given.
    ``backend`` takes the options of the backend it names (``context``,
    ``retries`` for ``processes``; ``address``, ``retries``, ``memory_limit``,
    ``dashboard`` for ``dask``), checked here.
    """
    cfg = dict(cfg or {})
    backend = cfg.pop("backend", {})
    if not isinstance(backend, dict):
        raise ValueError(f"{source}: backend must be a mapping, got {type(backend).__name__}")
    user_data = cfg.get("data")
    cfg = _merge(DEFAULT_CONFIG, cfg, "", source)
    if isinstance(user_data, dict) and user_data.get("folder") is not None:
        if "species" not in user_data:
            cfg["data"]["species"] = None
        if "n" not in user_data:
            cfg["data"]["n"] = None  # the whole folder
    cfg["backend"] = {**DEFAULT_CONFIG["backend"], **backend}
    data = cfg["data"]
    if (data["species"] is None) == (data["folder"] is None):
        raise ValueError(f"{source}: data needs exactly one of 'species' or 'folder', got species={_brief(data['species'])}, folder={_brief(data['folder'])}")
    if data["species"] is not None:
        from .data.species import list_species

        if data["species"] not in list_species():
            raise ValueError(f"{source}: data.species must be one of {list_species()}, got {_brief(data['species'])}")
    for key, low in (("n", 2), ("seed", 0)):
        if key == "n" and data["folder"] is not None and data["n"] is None:
            continue  # every tree of the folder
        if isinstance(data[key], bool) or not isinstance(data[key], int) or data[key] < low:
            whole = " (or null: the whole folder)" if key == "n" and data["folder"] is not None else ""
            raise ValueError(f"{source}: data.{key} must be an integer >= {low}{whole}, got {_brief(data[key])}")
    g = cfg["grid"]
    if not (isinstance(g, (list, tuple)) and len(g) == 2 and all(isinstance(x, int) and x >= 3 for x in g)):
        raise ValueError(f"{source}: grid must be [H, W] with integers >= 3, got {_brief(g)}")
    check_grid_limit(g, f"{source}: grid")
    if data["n"] is not None:
        check_limit("TREEGEN_MAX_TREES", data["n"], f"{source}: data.n {data['n']}")
    if data["max_branches"] is not None and (isinstance(data["max_branches"], bool) or not isinstance(data["max_branches"], int) or data["max_branches"] < 1):
        raise ValueError(f"{source}: data.max_branches must be an integer >= 1 or null, got {_brief(data['max_branches'])}")
    for key, value in cfg["weights"].items():
        if not _finite_nonnegative(value):
            raise ValueError(f"{source}: weights.{key} must be a finite number >= 0, got {_brief(value)}")
    reg = cfg["registration"]
    if reg["rotation"] not in ("so3", "upright", "none"):
        raise ValueError(f"{source}: registration.rotation must be 'so3', 'upright' or 'none', got {_brief(reg['rotation'])}")
    if reg["strategy"] not in ("auto", "exhaustive", "pruned"):
        raise ValueError(f"{source}: registration.strategy must be 'auto', 'exhaustive' or 'pruned', got {_brief(reg['strategy'])}")
    k = cfg["karcher"]
    if not isinstance(k["iterations"], int) or k["iterations"] < 1:
        raise ValueError(f"{source}: karcher.iterations must be an integer >= 1, got {_brief(k['iterations'])}")
    tol = k["tol"]
    if not _finite_nonnegative(tol):
        raise ValueError(f"{source}: karcher.tol must be a finite number >= 0, got {_brief(tol)}")
    from .template import check_min_support

    try:
        check_min_support(k["min_support"])
    except ValueError as exc:
        raise ValueError(f"{source}: karcher.{exc}") from None
    from .models import PCAGaussian

    try:  # the model's own checks, named by their key here
        PCAGaussian(**cfg["model"])
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{source}: model.{exc}") from None
    for key in ("samples", "seed"):
        if isinstance(cfg[key], bool) or not isinstance(cfg[key], int) or cfg[key] < 0:
            raise ValueError(f"{source}: {key} must be an integer >= 0, got {_brief(cfg[key])}")
    if cfg["output"] is not None and (not isinstance(cfg["output"], str) or not cfg["output"].strip()):
        raise ValueError(f"{source}: output must be a folder path (a string) or null (given by --out), got {_brief(cfg['output'])}")
    for key, value in (("registration.reparam", reg["reparam"]), ("render", cfg["render"])):
        if not isinstance(value, bool):
            raise ValueError(f"{source}: {key} must be true or false, got {_brief(value)}")
    backend = cfg["backend"]
    from .parallel.backends import BACKENDS

    if backend.get("name") not in BACKENDS:
        raise ValueError(f"{source}: backend.name must be one of {BACKENDS}, got {_brief(backend.get('name'))}")
    workers = backend.get("workers")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"{source}: backend.workers must be an integer >= 1 or null, got {_brief(workers)}")
    if backend["name"] == "inprocess" and workers not in (None, 1):
        raise ValueError(f"{source}: backend.workers must be null or 1 for the inprocess backend, got {_brief(workers)}")
    options = backend_options(backend["name"])
    unknown = sorted(set(backend) - {"name", "workers"} - set(options))
    if unknown:
        raise ValueError(
            f"{source}: unknown key backend.{_brief(unknown[0])} for the {backend['name']} backend; "
            f"expected name, workers{''.join(', ' + o for o in options)}"
        )
    from .parallel.backends import check_backend_options

    try:  # the values too, before any tree is generated or loaded
        check_backend_options(backend["name"], **{k: v for k, v in backend.items() if k != "name"})
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{source}: backend.{exc}") from None
    return cfg


def backend_options(name: str) -> list[str]:
    """Option names (besides ``workers``) that the backend ``name`` takes."""
    import inspect

    from .parallel.backends import DaskBackend, ProcessBackend

    cls = {"processes": ProcessBackend, "dask": DaskBackend}.get(name)
    if cls is None:
        return []
    return [p for p in inspect.signature(cls.__init__).parameters if p not in ("self", "workers")]


def _brief(value) -> str:
    """``repr`` of a config value cut short (a few items per level, short strings): errors never print a huge value."""
    import reprlib

    r = reprlib.Repr()
    r.maxlevel, r.maxlist, r.maxtuple, r.maxdict, r.maxset = 3, 6, 6, 6, 6
    r.maxstring, r.maxother, r.maxlong = 60, 60, 40
    return r.repr(value)


MAX_CONFIG_NODES = 10_000  # values in a config once its aliases are expanded (a config has a few dozen)


def load_config(path) -> dict:
    """Read and validate a YAML config file."""
    import yaml

    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: a folder, not a config file")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such config file")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a UTF-8 text file ({exc})") from None
    try:
        raw = yaml.load(text, Loader=_unique_key_loader())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        # PyYAML's own text quotes the source over several lines: one line, its problem and context
        parts = [getattr(exc, "context", None), getattr(exc, "problem", None)]
        what = "; ".join(str(x) for x in parts if x) or str(exc)
        raise ValueError(f"{path}{where}: not valid YAML ({' '.join(what.split())[:200]})") from exc
    if raw is None:  # an empty or truncated file must not start the default job
        raise ValueError(f"{path}: the config is empty; write at least the keys that differ from the defaults "
                         "(e.g. data: {species: shrub}), as in configs/")
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: a config must be a mapping of keys, got {type(raw).__name__}")
    return validate_config(raw, str(path))


def _unique_key_loader():
    import collections.abc

    import yaml

    class UniqueKeyLoader(yaml.SafeLoader):
        """A safe loader that refuses a key given twice in one mapping (YAML would keep the last silently), and a
        document whose aliases expand it beyond :data:`MAX_CONFIG_NODES` values (an alias bomb) before building it."""

        def construct_document(self, node):
            sizes = {}

            def expanded(n):  # values once every alias is expanded; shared nodes are counted once per use
                if id(n) not in sizes:
                    sizes[id(n)] = 0  # (a node reached again through itself counts 0: validation refuses such values)
                    children = n.value if isinstance(n, yaml.SequenceNode) else (
                        [x for kv in n.value for x in kv] if isinstance(n, yaml.MappingNode) else [])
                    total = 1
                    for child in children:
                        total += expanded(child)
                        if total > MAX_CONFIG_NODES:
                            break
                    sizes[id(n)] = total
                return sizes[id(n)]

            if expanded(node) > MAX_CONFIG_NODES:
                raise yaml.constructor.ConstructorError(
                    None, None, f"the document expands to more than {MAX_CONFIG_NODES} values through its aliases "
                    "(*name); a config has a few dozen", node.start_mark)
            return super().construct_document(node)

        def construct_mapping(self, node, deep=False):
            seen = set()
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":  # "<<: *defaults", which keys may override
                    continue
                key = self.construct_object(key_node, deep=deep)
                if not isinstance(key, collections.abc.Hashable):
                    continue  # SafeLoader's own error follows
                if key in seen:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"key {key!r} is given twice in one mapping", key_node.start_mark)
                seen.add(key)
            return super().construct_mapping(node, deep)

    return UniqueKeyLoader


def load_trees(cfg: dict) -> TreeBatch:
    """The collection a config names: a generated species or every tree in a folder."""
    data = cfg["data"]
    grid = tuple(cfg["grid"])
    if data["species"] is not None:
        from .data.species import generate_tree, tree_seed

        trees = [generate_tree(data["species"], tree_seed(data["seed"], i), grid=grid, max_branches=data["max_branches"])
                 for i in range(data["n"])]
        return TreeBatch.cat(trees)
    from .datasets import TreeFolderDataset

    try:
        ds = TreeFolderDataset(data["folder"])
    except FileNotFoundError as exc:
        raise FileNotFoundError(f"data.folder: {exc}") from None
    count = len(ds) if data["n"] is None else min(len(ds), data["n"])
    if count < 2:  # before the Karcher mean, not after it
        raise ValueError(f"data.folder {data['folder']} holds {len(ds)} tree(s); a fit needs at least 2")
    items = [ds[i] for i in range(count)]
    for i, item in enumerate(items):
        if item.grid_size != grid:
            file, j = ds.locate(i)
            raise ValueError(f"{file}: tree {j} has grid {list(item.grid_size)}, but the config's grid is {list(grid)}")
    return TreeBatch.cat(items)


def _write_json(path: Path, payload: dict) -> None:
    with atomic_write(path, "w") as f:
        json.dump(payload, f, indent=2, sort_keys=True)


def _render(trees, path, **kw):
    from .render import render_trees

    return render_trees(trees, path=path, **kw)


def run_fit(cfg: dict, out: Path | None = None, progress: bool = True) -> dict:
    """Fit a model as a validated config says; returns the summary written to ``summary.json``."""
    cfg = validate_config(cfg)
    if out is None and cfg["output"] is None:
        raise ValueError("no output folder: the config's output is null, so give one (--out on the command line)")
    out = Path(out if out is not None else cfg["output"])
    if cfg["render"]:
        from .render import check_renderer

        check_renderer()  # before the fit, not after it
    for name in _RUN_OUTPUTS + ("summary.json",):  # before the fit, not after it
        check_replaceable(out / name, name in _RUN_FOLDERS)
    with staged_outputs(out, lambda name: name in _RUN_OUTPUTS) as stage:
        summary = _fit_into(cfg, out, stage, progress)
        # the mark of a completed run: gone while the outputs are moved, written after them
        (out / "summary.json").unlink(missing_ok=True)
    _write_json(out / "summary.json", summary)
    return summary


_RUN_OUTPUTS = ("config.yaml", "model.npz", "mean.npz", "registered.npz", "previews", "tensorboard")
_RUN_FOLDERS = ("previews", "tensorboard")


def _fit_into(cfg: dict, out: Path, stage: Path, progress: bool) -> dict:
    """The fit of :func:`run_fit`, its files written into ``stage`` (checkpoints into ``out``); returns the summary."""
    from torch.utils.tensorboard import SummaryWriter

    from .karcher import CheckpointMismatch, karcher_mean
    from .parallel import CheckpointError
    from .models import PCAGaussian

    torch.manual_seed(cfg["seed"])
    t0 = time.perf_counter()
    trees = load_trees(cfg)
    t_data = time.perf_counter() - t0
    backend = None
    if cfg["backend"]["name"] != "inprocess":
        from .parallel import get_backend

        try:
            backend = get_backend(cfg["backend"])
        except OSError as exc:  # a scheduler that does not answer: named as the config's key
            raise OSError(f"backend.{exc}") from exc
    reg = dict(cfg["weights"], **cfg["registration"])
    try:
        # a killed fit resumes from its last completed Karcher iteration; the
        # folder is keyed by everything the mean depends on, so another config starts afresh
        import hashlib

        key = {k: cfg[k] for k in ("data", "grid", "weights", "registration", "karcher")}
        digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
        run = {"iterations": cfg["karcher"]["iterations"], "tol": cfg["karcher"]["tol"],
               "min_support": cfg["karcher"]["min_support"], "backend": backend, "progress": progress}
        folder = out / "checkpoint" / digest
        try:
            km = karcher_mean(trees, checkpoint=folder, **run, **reg)
        except CheckpointMismatch:  # the same config on other trees (a changed folder): start afresh
            from .parallel import Checkpoint

            Checkpoint(folder).clear()
            km = karcher_mean(trees, checkpoint=folder, **run, **reg)
        except CheckpointError as exc:  # damaged beyond the step kept before it: kept aside, the fit starts afresh
            aside = temp_name(folder.parent, f"{folder.name}.damaged-{time.strftime('%Y%m%d-%H%M%S')}-")
            folder.rename(aside)
            warnings.warn(f"the Karcher checkpoint could not be read ({exc}); it is kept as {aside} and the mean "
                          "is computed afresh", RuntimeWarning, stacklevel=2)
            km = karcher_mean(trees, checkpoint=folder, **run, **reg)
    except BaseException:
        if backend is not None:
            backend.close(abort=True)  # Ctrl-C or SIGTERM: the workers stop now
        raise
    if backend is not None:
        backend.close()
    t_mean = time.perf_counter() - t0 - t_data
    m = cfg["model"]
    n_comp = m["n_components"]
    n_max = km.registered.batch_size - 1
    if isinstance(n_comp, int) and n_comp > n_max:
        n_comp = n_max
    model = PCAGaussian(n_components=n_comp, lambda_p=cfg["weights"]["lambda_p"], truncation=m["truncation"],
                        min_branch_fraction=m["min_branch_fraction"], presence=m["presence"])
    model.fit(km.registered, branch_counts=km.template.branches if m["presence"] == "sampled" else None,
              template=km.mean)
    t_fit = time.perf_counter() - t0 - t_data - t_mean
    from .io.trees import save

    with atomic_write(stage / "config.yaml", "w") as f:
        import yaml

        yaml.safe_dump(cfg, f, sort_keys=False)
    model.save(stage / "model.npz")
    save(stage / "mean.npz", km.mean)
    save(stage / "registered.npz", km.registered)
    ratio = model.explained_variance_ratio_.detach().cpu().numpy()
    summary = {
        "trees": int(trees.batch_size),
        "branches": trees.num_branches_per_tree().tolist(),
        "karcher_energies": km.energies,
        "karcher_iterations": km.iterations,
        "karcher_converged": km.converged,
        "karcher_stalled": km.stalled,
        "layout_slots": int(km.registered.num_slots),
        "template": dict(km.template.summary(), support=km.template.support.tolist(),
                         coverage=km.template.coverage.tolist()),
        "n_components": int(model.n_components_),
        "explained_variance_ratio": ratio.tolist(),
        "description_length": np.cumsum(ratio).tolist(),
        "seconds": {"data": t_data, "karcher_mean": t_mean, "pca": t_fit},
    }
    t_check = time.perf_counter()
    summary.update(check_samples(model, trees, seed=cfg["seed"]))
    summary["seconds"]["checks"] = time.perf_counter() - t_check
    writer = SummaryWriter(str(stage / "tensorboard"))
    try:
        for i, e in enumerate(km.energies):
            writer.add_scalar("karcher/energy", e, i)
        writer.add_scalar("template/slots", km.template.num_slots, 0)
        writer.add_scalar("template/coverage_mean", summary["template"]["coverage_mean"], 0)
        writer.add_histogram("template/coverage", km.template.coverage, 0)
        writer.add_histogram("template/support", km.template.support, 0)
        writer.add_scalar("samples/invalid", summary["validity"]["invalid"], 0)
        for name, value in summary["fidelity"]["ks"].items():
            writer.add_scalar(f"samples/ks_{name}", value, 0)
        for i, (r, c) in enumerate(zip(ratio, np.cumsum(ratio))):
            writer.add_scalar("pca/explained_variance_ratio", float(r), i + 1)
            writer.add_scalar("pca/cumulative_energy", float(c), i + 1)
        if cfg["render"]:
            t_r = time.perf_counter()
            previews = stage / "previews"
            g = torch.Generator().manual_seed(cfg["seed"])
            images = {"mean": _render(km.mean, previews / "mean.png", size=(480, 480))}
            k = min(3, model.n_components_)
            modes = TreeBatch.cat([model.mode(i, _MODE_TAUS) for i in range(k)])
            images["modes"] = _render(modes, previews / "modes.png", size=(200, 240), columns=len(_MODE_TAUS))
            if cfg["samples"]:
                samples = model.sample(cfg["samples"], generator=g)
                images["samples"] = _render(samples, previews / "samples.png", size=(240, 240), columns=min(4, cfg["samples"]))
            for name, img in images.items():
                writer.add_image(f"previews/{name}", img, dataformats="HWC")
            summary["seconds"]["previews"] = time.perf_counter() - t_r
    finally:
        writer.close()
    summary["seconds"]["total"] = time.perf_counter() - t0
    return summary


CHECK_SAMPLES = 1000  # samples the fit checks for validity and compares with the training trees
CHECK_BYTES = 2**31  # of sampled points at a time (a model of up to 174 slots of 32x32 draws its 1,000 in one)
CHECK_TOTAL_BYTES = 2**32  # of sampled points in all
CHECK_LEAST = 100


def check_samples(model, trees: TreeBatch, seed: int = 0, n: int = CHECK_SAMPLES) -> dict:
    """Validity of ``n`` samples and their KS distances to ``trees`` (the training trees), per statistic.

    Fewer than ``n`` (at least ``CHECK_LEAST``) for large trees: ``CHECK_TOTAL_BYTES`` of points in all.
    Returns ``{"validity": counts, "fidelity": {"samples": n, "ks": {statistic: distance}}}``
    (see :func:`treegen.metrics.tree_validity` and :mod:`treegen.metrics.shape`).
    """
    from .metrics.generation import ks_distance
    from .metrics.shape import tree_statistics
    from .metrics.validity import tree_validity

    g = torch.Generator().manual_seed(int(seed) + 1)
    ground = float(model.ground_) if hasattr(model, "ground_") else None
    # in blocks of at most CHECK_BYTES of points (1,000 samples of a 2,000-branch model are 30 GB), and no more
    # than CHECK_TOTAL_BYTES of them in all (at least CHECK_LEAST samples): the check costs less than the fit
    slots = int(model.parent_.shape[0]) if hasattr(model, "parent_") else trees.num_slots
    per_tree = 4 * slots * trees.grid_size[0] * trees.grid_size[1] * 3
    n = min(n, max(CHECK_LEAST, CHECK_TOTAL_BYTES // per_tree))
    block = max(1, min(n, CHECK_BYTES // per_tree))
    counts, stats = {}, []
    for start in range(0, n, block):
        samples = model.sample(min(block, n - start), generator=g)
        for k, c in tree_validity(samples, ground=ground).counts().items():
            counts[k] = counts.get(k, 0) + c
        stats.append(tree_statistics(samples))
    a = {k: torch.cat([s[k] for s in stats]) for k in stats[0]}
    b = tree_statistics(trees)
    return {"validity": dict(counts, samples=n),
            "fidelity": {"samples": n, "ks": {k: ks_distance(a[k], b[k]) for k in a}}}


def run_sample(model_dir, n: int, seed: int, out, truncation: float | None = None, render: bool = True,
               meshes: bool = True, progress: bool = False) -> dict:
    """Sample ``n`` trees from a fitted run (or a model file) into ``out``: tree files, OBJ and GLB meshes, a preview grid.

    ``progress``: a tqdm bar over the trees written (off where stderr is not a terminal).
    """
    from .io.mesh import export_mesh
    from .io.trees import save
    from .models import TreeGenerator

    model_path = Path(model_dir)
    if model_path.is_dir():
        model_path = model_path / "model.npz"
    preview = bool(render and n)
    if preview:
        from .render import check_renderer

        check_renderer()  # before the work, not after it
    model = TreeGenerator.load(model_path)
    g = torch.Generator().manual_seed(seed)
    kw = {} if truncation is None else {"truncation": truncation}
    trees = model.sample(n, generator=g, **kw)
    out = Path(out)
    names = ["samples.npz"]
    with staged_outputs(out, _is_sample_output) as stage:
        save(stage / "samples.npz", trees)
        from tqdm.auto import tqdm

        for i in tqdm(range(n), desc="write samples", unit="tree", disable=not progress or None):
            one = trees[i]
            names.append(save(stage / f"sample_{i:04d}.npz", one).name)
            if meshes:
                names.append(export_mesh(one, stage / f"sample_{i:04d}.obj").name)
                names.append(export_mesh(one, stage / f"sample_{i:04d}.glb", colors="depth").name)
        if preview:
            _render(trees, stage / "samples.png", size=(240, 240), columns=min(4, n))
    payload = {"model": str(model_path), "n": n, "seed": seed, "files": [str(out / name) for name in names]}
    if preview:
        payload["preview"] = str(out / "samples.png")
    return payload


def _is_sample_output(name: str) -> bool:
    """Files that :func:`run_sample` writes: a re-run replaces all of them."""
    return name in ("samples.npz", "samples.png") or re.fullmatch(r"sample_\d{4,}\.(npz|obj|glb)", name) is not None
