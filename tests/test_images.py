"""The CLI's plain-NumPy figures: exact pixels."""
import imageio.v2 as imageio
import numpy as np

from analyses.images import heatmap, scatter, upscale, write_png


def test_upscale_repeats_each_pixel_as_a_block():
    img = np.arange(4, dtype=np.uint8).reshape(2, 2)
    up = upscale(img, 3)
    assert up.shape == (6, 6)
    assert (up[:3, :3] == 0).all() and (up[:3, 3:] == 1).all() and (up[3:, :3] == 2).all() and (up[3:, 3:] == 3).all()


def test_heatmap_draws_white_lines_before_the_given_rows_and_columns():
    img = heatmap(np.zeros((4, 4)), 2, rows=[2], cols=[1])
    assert img.shape == (8, 8, 3)
    assert (img[4] == 255).all() and (img[:, 2] == 255).all()
    assert not (img[1, 0] == 255).all()  # elsewhere the colour map's colour of 0


def test_scatter_puts_the_extremes_in_opposite_corners():
    pts = np.array([[0.0, 0.0], [10.0, 5.0]])
    img = scatter([(pts[:1], (255, 0, 0)), (pts[1:], (0, 0, 255))], size=40, dot=2)
    assert tuple(img[37, 2]) == (255, 0, 0)  # the smallest x and y: bottom left
    assert tuple(img[2, 37]) == (0, 0, 255)  # the largest: top right
    assert tuple(img[20, 20]) == (255, 255, 255)


def test_write_png_round_trips(tmp_path):
    img = (np.arange(5 * 7 * 3) % 256).astype(np.uint8).reshape(5, 7, 3)
    write_png(tmp_path / "a.png", img)
    assert np.array_equal(imageio.imread(tmp_path / "a.png"), img)
    assert [p.name for p in tmp_path.iterdir()] == ["a.png"]
