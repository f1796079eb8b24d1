"""Single runs: the stick-figure GIF of a very short run."""
import numpy as np
import pytest

from jaxbiped.study import single as simulate
from jaxbiped.plots import single as single_plots


def test_gif_is_written_for_a_short_run(tmp_path):
    PIL = pytest.importorskip("PIL.Image")
    # 0.3 s of standing (no walking step yet), with a push so that the arrow is drawn
    res = simulate.run_single(duration=0.3, walk_steps=1, push_force=10.0, push_start=0.1, push_duration=0.1,
                              record_every=10)
    st = res["stick"]
    n = len(res["t"])
    assert st["legs"].shape == (n, 2, 5, 2) and st["soles"].shape == (n, 2, 2, 2) and st["base"].shape == (n, 5, 2)
    # standing pose: hips at the base origin, soles on the ground, below the hip
    np.testing.assert_allclose(st["legs"][0, :, 0], np.broadcast_to(res["q"][0, :2], (2, 2)), atol=1e-6)
    assert np.all(np.abs(st["soles"][0, :, :, 1]) < 2e-3)
    path = single_plots.write_gif(res, tmp_path / "walk.gif")
    assert path.exists() and path.read_bytes()[:4] == b"GIF8"
    assert path.stat().st_size < 5e6
    with PIL.open(path) as im:
        assert im.n_frames == int(np.ceil(n / 4))  # 100 Hz samples at 25 fps: every 4th
