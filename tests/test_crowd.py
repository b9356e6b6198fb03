"""The crowd generator: many skinned demo figures on one ground, valid USD, element count as documented."""

import numpy as np
import pytest

from warp_ao.scenes.crowd import characters_for, figure_vertices, ground_vertices, write_crowd
from warp_ao.usd.reader import StageReader
from warp_ao.usd.validate import validate_stage

DETAIL = 0.3


@pytest.fixture(scope="module")
def crowd(tmp_path_factory):
    return write_crowd(tmp_path_factory.mktemp("crowd") / "crowd.usdc", characters=3, frames=6, detail=DETAIL)


def test_crowd_elements_and_skinning(crowd):
    reader = StageReader(crowd)
    scene = reader.scene
    figures = [m for m in scene.meshes if m.path.startswith("/World/Crowd/")]
    assert len(scene.skeletons) == 3, "one skeleton per figure"
    assert len(figures) == 3 * 6 and all(m.skin is not None for m in figures), "six skinned meshes per figure"
    ground = [m for m in scene.meshes if m.path == "/World/Ground"]
    assert len(ground) == 1 and ground[0].is_static
    assert scene.vertex_count == 3 * figure_vertices(DETAIL) + ground_vertices(3)
    assert reader.frames() == [float(t) for t in range(1, 7)]


def test_crowd_figures_move_out_of_step(crowd):
    from warp_ao.geometry import SceneGeometry

    reader = StageReader(crowd)
    geometry = SceneGeometry(reader.scene)
    poses = []
    for t in (1.0, 4.0):
        geometry.update(reader.pose(t))
        poses.append(geometry.check_finite().copy())
    moved = np.linalg.norm(poses[1] - poses[0], axis=1)
    starts = np.cumsum([0] + [m.point_count for m in reader.scene.meshes])
    # Per figure torso: how far it moved; random time offsets make the figures' motions differ.
    torsos = [i for i, m in enumerate(reader.scene.meshes) if m.path.endswith("/Torso")]
    motion = [moved[starts[i] : starts[i + 1]].mean() for i in torsos]
    assert max(motion) > 1e-3, "the figures are animated"
    assert np.ptp(motion) > 1e-4, f"figures move out of step: {motion}"


def test_crowd_validates(crowd):
    assert validate_stage(crowd) == []


@pytest.mark.parametrize("target", [10_000, 100_000])
def test_characters_for_hits_the_target(target):
    characters = characters_for(target, detail=1.0)
    count = characters * figure_vertices(1.0) + ground_vertices(characters)
    assert abs(count - target) <= figure_vertices(1.0), (characters, count)
