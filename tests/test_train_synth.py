"""Synthetic scenes for VisibNet: seeded generation, exact depth, similarity alignment."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from sfmaudit.train.raycast import Box, Material, Quad, cast, flatten, look_at, texture_transforms
from sfmaudit.train.synth import random_scene, similarity


@pytest.fixture(scope="module")
def textures(tmp_path_factory) -> list[Path]:
    rng = np.random.default_rng(0)
    folder = tmp_path_factory.mktemp("tex")
    paths = []
    for i in range(6):
        img = cv2.resize(rng.integers(0, 256, (16, 16, 3)).astype(np.uint8), (128, 128))
        paths.append(folder / f"t{i}.png")
        cv2.imwrite(str(paths[-1]), img)
    return paths


def test_random_scenes_are_seeded_and_vary(textures):
    a, b, c = (random_scene("s", seed, textures) for seed in (3, 3, 4))
    assert [p.tolist() for p in a.poses] == [p.tolist() for p in b.poses]
    assert a.textures == b.textures and len(a.shapes) == len(b.shapes)
    assert [p.tolist() for p in a.poses] != [p.tolist() for p in c.poses]


def test_cast_depth_is_camera_z_of_the_nearest_surface():
    mat = Material("t", "t", 1.0, 1.0)
    wall = Quad((-5, -5, 4), (10, 0, 0), (0, 10, 0), mat)  # the plane z = 4
    box = Box((0, 0, 2), (0.5, 0.5, 0.5), 0, mat)  # its front face at z = 1.75
    prims = flatten([wall, box])
    tex = {"t": np.full((8, 8, 3), 0.5, np.float32)}
    pose = look_at(np.zeros(3), np.array([0, 0, 1.0]))
    rgb, depth = cast(
        prims,
        texture_transforms(len(prims), np.random.default_rng(0)),
        tex,
        pose,
        (64, 48, 50.0),
        np.array([0, 2.0, 0]),
        1,
        0.5,
    )
    assert rgb.shape == (48, 64, 3)
    assert depth[24, 32] == pytest.approx(1.75, abs=1e-3)
    assert depth[2, 2] == pytest.approx(4.0, abs=1e-3)


def test_similarity_recovers_scale_rotation_translation():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(30, 3))
    angle = 0.7
    rot = np.array(
        [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    )
    dst = 2.5 * src @ rot.T + np.array([1.0, -2.0, 0.5])
    scale, r, t = similarity(src, dst)
    assert scale == pytest.approx(2.5) and np.allclose(r, rot) and np.allclose(t, [1, -2, 0.5])
