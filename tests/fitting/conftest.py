"""Photo sets for the fitting tests (the materials are in fitting_helpers.py)."""

from __future__ import annotations

import pytest


@pytest.fixture
def photo_set():
    """A function ``(maps, given, held, seed) -> (obs_given, obs_held, photos_srgb, poses)``."""
    from surfacenet_cli.fitting import synthetic as S

    def make(maps, given: int = 5, held: int = 0, seed: int = 0):
        import torch

        g = torch.Generator().manual_seed(seed)
        poses = S.draw_poses(given + held, generator=g)
        photos, _ = S.shoot_rectified(maps, poses, generator=g)
        obs = S.observations_from_photos(photos, poses)
        return obs.select(list(range(given))), obs.select(list(range(given, given + held))) if held else None, \
            photos, poses

    return make
