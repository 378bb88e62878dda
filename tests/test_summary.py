"""Trees into tensorboard: meshes that are the trees' own and a preview image, read back from the event file."""

import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.util import tensor_util
from torch.utils.tensorboard import SummaryWriter

import treegen
from treegen.data.species import generate_trees
from treegen.io.mesh import tree_to_mesh


def _events(folder):
    ea = EventAccumulator(str(folder), size_guidance={"tensors": 0, "images": 0})
    ea.Reload()
    return ea


def _tensor(ea, tag):
    return tensor_util.make_ndarray(ea.Tensors(tag)[0].tensor_proto)


def test_log_trees_writes_each_trees_mesh_and_one_preview(tmp_path):
    from treegen.render import check_renderer

    try:
        check_renderer()
    except RuntimeError as exc:  # as test_render.py: only a missing GL context may skip
        if "renderer could not start" not in str(exc):
            raise
        pytest.skip(f"no offscreen OpenGL here: {exc}")
    trees = generate_trees("shrub", 3, seed=0, grid=(8, 8), max_branches=10)
    with SummaryWriter(str(tmp_path)) as writer:
        treegen.log_trees(writer, "samples", trees, step=5, max_trees=2, size=(120, 100))
    ea = _events(tmp_path)
    assert sorted(t for t in ea.Tags()["tensors"] if t.endswith("_VERTEX")) == ["samples/mesh_0_VERTEX",
                                                                                "samples/mesh_1_VERTEX"]
    for i in range(2):
        mesh = tree_to_mesh(trees, i, colors="depth")
        np.testing.assert_allclose(_tensor(ea, f"samples/mesh_{i}_VERTEX")[0], mesh.vertices, rtol=0, atol=1e-6)
        assert np.array_equal(_tensor(ea, f"samples/mesh_{i}_FACE")[0], mesh.faces)
        assert np.array_equal(_tensor(ea, f"samples/mesh_{i}_COLOR")[0], mesh.visual.vertex_colors[:, :3])
    (image,) = ea.Images("samples/preview")
    assert image.step == 5 and (image.width, image.height) == (240, 100)


def test_log_trees_without_a_renderer_still_writes_the_meshes_and_warns(tmp_path, monkeypatch):
    import treegen.render

    def no_gl(*args, **kwargs):
        raise RuntimeError("the offscreen renderer could not start")

    monkeypatch.setattr(treegen.render, "render_trees", no_gl)
    trees = generate_trees("herb", 1, seed=0, grid=(6, 6))
    with SummaryWriter(str(tmp_path)) as writer, pytest.warns(RuntimeWarning, match="no preview image for 'x'"):
        treegen.log_trees(writer, "x", trees)
    ea = _events(tmp_path)
    assert "x/mesh_0_VERTEX" in ea.Tags()["tensors"] and not ea.Tags()["images"]
    with pytest.raises(TypeError, match="writer must be a tensorboard SummaryWriter"):
        treegen.log_trees(object(), "x", trees)
    with pytest.raises(ValueError, match="max_trees must be an integer >= 1, got 0"):
        treegen.log_trees(writer, "x", trees, max_trees=0)
    with pytest.raises(TypeError, match="trees must be a TreeBatch, got Tensor"):
        treegen.log_trees(writer, "x", torch.zeros(3))
