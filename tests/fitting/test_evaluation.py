"""make eval's photo-set part on tiny materials, with a stand-in network."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from fitting_helpers import bumpy_material  # noqa: E402

from surfacenet_cli.fitting import evaluation as EV  # noqa: E402
from surfacenet_cli.fitting import synthetic as S  # noqa: E402
from surfacenet_cli.training import metrics as M  # noqa: E402


def test_the_srgb_gain_recovers_a_known_exposure_even_on_a_glossy_material():
    maps = bumpy_material(32)
    maps[:, 6] = 0.08  # glossy: its highlight would dominate a least-squares gain
    poses = S.Poses(torch.tensor([[0.1, 0.0, 1.5]]), torch.tensor([[0.1, 0.0, 1.5]]))
    photos, gains = S.shoot_rectified(maps, poses, noise_std=0.0, generator=torch.Generator().manual_seed(0))
    obs = S.observations_from_photos(photos, poses)
    assert EV.fit_gain_srgb(maps, obs) == pytest.approx(float(gains[0]), rel=0.02)


def test_the_report_has_every_method_and_the_fit_beats_the_trivial_maps():
    materials = [("a", "g1", bumpy_material(32, seed=1)), ("b", "g2", bumpy_material(32, seed=2))]

    def network(photo):  # a stand-in: the trivial maps of the photo
        return M.trivial_baseline(torch.from_numpy(photo).permute(2, 0, 1)[None])

    done = []
    report = EV.evaluate_photo_sets(materials, network, given=3, held=2, on_item=lambda d, t: done.append(d))
    assert done == [1, 2] and report.size == 32 and len(report.rows) == 2
    means = report.means()
    assert set(means) == set(EV.METHODS)
    assert means["set"]["relit"] < means["set_trivial"]["relit"]
    assert means["set"]["normal"] < means["set_trivial"]["normal"]  # better than flat
    assert report.means("g1") and not report.means("nope")
    table = EV.format_photo_set_table(report)
    assert "set/triv" in table and "refine/netw" in table and "[g2]" in table
    doc = report.to_json()
    assert doc["given"] == 3 and doc["rows"][0]["values"]["refine"]["flash_found"] in (0.0, 1.0)
