"""The shortest-path forest: exact Dijkstra, analytic thickness, anisotropic spacing."""

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from mri_anatomy import LabelVolume
from mri_anatomy.thickness import ForestParams, fat_forest, reachable_fat, thickness_forest
from .conftest import oblique_affine


def explicit_graph_forest(skin, fat, affine):
    """Baseline: scipy's Dijkstra on an explicitly built 26-neighbour graph."""
    nodes = np.flatnonzero(skin | fat)
    index = -np.ones(skin.size, np.int64)
    index[nodes] = np.arange(len(nodes))
    ijk = np.column_stack(np.unravel_index(nodes, skin.shape))
    rows, cols, weights = [], [], []
    for step in np.array(np.meshgrid(*[[-1, 0, 1]] * 3, indexing="ij")).reshape(3, -1).T:
        if not step.any():
            continue
        nb = ijk + step
        ok = np.all((nb >= 0) & (nb < skin.shape), axis=1)
        target = index[np.ravel_multi_index(nb[ok].T, skin.shape)]
        valid = target >= 0
        src = np.flatnonzero(ok)[valid]
        tgt = target[valid]
        enter_fat = fat.flat[nodes[tgt]] & ~skin.flat[nodes[tgt]]  # paths enter fat only
        rows.append(src[enter_fat])
        cols.append(tgt[enter_fat])
        weights.append(np.full(enter_fat.sum(), np.linalg.norm(affine[:3, :3] @ step)))
    graph = coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(len(nodes), len(nodes))).tocsr()
    roots = index[np.flatnonzero(skin)]
    dist, pred, source = dijkstra(graph, indices=roots, min_only=True, return_predecessors=True)
    return nodes, dist, source


@pytest.mark.parametrize("affine", [np.eye(4), np.diag([0.9, 0.9, 3.0, 1.0]),
                                    oblique_affine((1.0, 1.2, 2.0))])
def test_forest_is_exact_dijkstra(affine, rng):
    shape = (18, 16, 12)
    skin = np.zeros(shape, bool)
    skin[:, :, :2] = True
    fat = (rng.random(shape) < 0.75) & ~skin
    forest = fat_forest(skin, fat, affine)
    nodes, dist, _ = explicit_graph_forest(skin, fat, affine)
    reached = np.isfinite(dist) & fat.flat[nodes]
    np.testing.assert_array_equal(forest.fat_index, nodes[reached])
    # computed in float64, stored in float32
    np.testing.assert_allclose(forest.path_mm, dist[reached], rtol=2e-7, atol=1e-6)
    assert forest.path_mm.dtype == np.float32 and forest.root.dtype == np.int32
    # the reach-only pass keeps exactly the forest's voxels, with or without a depth limit
    np.testing.assert_array_equal(np.flatnonzero(reachable_fat(skin, fat, affine)),
                                  forest.fat_index)
    capped = fat_forest(skin, fat, affine, params=ForestParams(max_depth_mm=4.0))
    np.testing.assert_array_equal(
        np.flatnonzero(reachable_fat(skin, fat, affine, max_depth_mm=4.0)), capped.fat_index)
    # a path from a fat voxel back to its root has the stated length
    voxel = int(forest.fat_index[np.argmax(forest.path_mm)])
    path = forest.path(voxel)
    assert path[-1] == forest.root[np.searchsorted(forest.fat_index, voxel)]
    assert skin.flat[path[-1]] and all(fat.flat[v] for v in path[:-1])
    steps = np.diff(np.column_stack(np.unravel_index(path, shape)), axis=0)
    length = np.linalg.norm(steps @ np.asarray(affine)[:3, :3].T, axis=1).sum()
    assert length == pytest.approx(forest.path_mm.max())


def test_branches_run_from_each_root_to_the_deepest_voxel_of_its_tree(rng):
    shape = (14, 12, 10)
    skin = np.zeros(shape, bool)
    skin[:, :, :2] = True
    fat = (rng.random(shape) < 0.7) & ~skin
    forest = fat_forest(skin, fat, oblique_affine((1.0, 1.2, 2.0)))
    deepest = forest.deepest()
    pos = np.searchsorted(forest.skin_index, forest.root)
    for k in np.flatnonzero(forest.rooted)[:40]:
        tree = forest.root == forest.skin_index[k]
        assert forest.path_mm[np.searchsorted(forest.fat_index, deepest[k])] == \
            forest.path_mm[tree].max()
    assert (deepest[np.setdiff1d(np.arange(forest.n_skin), pos)] == -1).all()
    rows = forest.branches(np.arange(forest.n_skin), deepest=deepest)
    for k in range(forest.n_skin):
        row = rows[k][rows[k] >= 0].tolist()
        assert row[0] == forest.skin_index[k]
        if deepest[k] >= 0:
            assert row == forest.path(int(deepest[k]))[::-1]
        else:
            assert row == [forest.skin_index[k]]


def slab(shape=(40, 40, 50), skin_layers=2, fat_layers=20):
    skin = np.zeros(shape, bool)
    fat = np.zeros(shape, bool)
    skin[:, :, :skin_layers] = True
    fat[:, :, skin_layers:skin_layers + fat_layers] = True
    return skin, fat


@pytest.mark.parametrize("spacing", [(1.0, 1.0, 1.0), (0.8, 0.8, 3.0), (2.0, 1.5, 0.7)])
def test_flat_fat_layer_has_its_thickness_everywhere(spacing):
    """Fat 20 voxels thick under the skin: 20 slice spacings, at every skin voxel."""
    skin, fat = slab()
    forest = fat_forest(skin, fat, np.diag(list(spacing) + [1.0]))
    np.testing.assert_allclose(forest.thickness_mm, 20 * spacing[2], atol=1e-9)
    volume = forest.thickness_volume(trees=False)
    assert volume.spacing == pytest.approx(spacing)
    assert np.all(volume.data[skin] > 0) and np.all(volume.data[~skin] == 0)
    # with the trees: every fat voxel carries the thickness of the skin point it belongs to
    trees = forest.thickness_volume().data
    np.testing.assert_allclose(trees[fat], 20 * spacing[2], atol=1e-6)
    assert np.all(trees[~(skin | fat)] == 0)


def test_paper_literal_measures_are_available_and_bound_the_thickness():
    skin, fat = slab()
    for mode in ("euclidean", "path"):
        forest = fat_forest(skin, fat, np.eye(4), params=ForestParams(thickness_from=mode))
        assert np.all(forest.thickness_mm >= 20 - 1e-9)
    with pytest.raises(ValueError, match="thickness_from"):
        ForestParams(thickness_from="normal")


def test_curved_layer_under_a_convex_skin():
    """A spherical shell: trees converge inward, yet every skin voxel gets the thickness."""
    g = np.indices((80, 80, 80)).transpose(1, 2, 3, 0) - 39.5
    r = np.linalg.norm(g, axis=-1)
    forest = fat_forest((r < 38) & (r >= 36), (r < 36) & (r >= 20), np.eye(4))
    assert forest.n_skin == ((r < 38) & (r >= 36)).sum()
    np.testing.assert_allclose(forest.thickness_mm, 16.0, atol=1.0)


def test_skin_without_fat_gets_zero_not_a_gap():
    skin, fat = slab()
    fat[:20] = False  # half of the body has no fat under the skin
    forest = fat_forest(skin, fat, np.eye(4))
    t = forest.thickness_volume().data
    # away from the edge of the fat: 0 where there is none, its thickness where there is
    assert np.all(t[:10][skin[:10]] == 0)
    np.testing.assert_allclose(t[34:][skin[34:]], 20.0, atol=0.2)


def test_fat_is_reached_only_through_fat():
    skin, fat = slab()
    island = np.zeros_like(fat)
    island[10:15, 10:15, 30:35] = True  # fat not connected to the layer
    forest = fat_forest(skin, fat | island, np.eye(4))
    assert not np.isin(np.flatnonzero(island), forest.fat_index).any()
    capped = fat_forest(skin, fat, np.eye(4), params=ForestParams(max_depth_mm=10.0))
    assert capped.path_mm.max() <= 10.0


def test_forest_from_labels_and_inputs_unchanged():
    skin, fat = slab((20, 20, 30), fat_layers=10)
    data = np.where(skin, 1, np.where(fat, 2, 3)).astype(np.uint8)
    data.setflags(write=False)
    labels = LabelVolume(data, np.eye(4), {1: "skin", 2: "subcutaneous_fat", 3: "inner_body"})
    forest = thickness_forest(labels)
    assert forest.n_fat == fat.sum() and not forest.thickness_mm.flags.writeable
    np.testing.assert_array_equal(labels.data, data)
    assert "ThicknessForest" in repr(forest)
