"""Map products a person or ROS map_server can use: PNG, PGM + YAML."""
from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from cairn.bench.sim import simulate_run, square_room
from cairn.graph.config import MapConfig
from cairn.graph.occupancy import OccupancyGrid, build_occupancy_grid
from cairn.graph.render import (MapFormatError, parse_map_yaml, read_map_yaml, read_pgm, render_map_yaml,
                          render_pgm, render_png)


def small_grid() -> OccupancyGrid:
    """5 rows x 4 columns at 0.5 m: one occupied cell at row 4 (highest y), column 1; row 0 free."""
    lo = np.zeros((5, 4), np.float32)
    lo[4, 1] = 3.0
    lo[0, :] = -3.0
    return OccupancyGrid(lo, np.array([-1.0, 2.5]), 0.5)


@pytest.fixture(scope="module")
def room_grid():
    run = simulate_run(square_room(6.0, inset_m=1.5), 150, np.random.default_rng(1), "none")
    return build_occupancy_grid(run.true_poses, [s.points() for s in run.scans], 0.1, MapConfig())


def test_png_decodes_north_up_with_three_grey_levels():
    image = Image.open(io.BytesIO(render_png(small_grid())))
    assert image.format == "PNG" and image.mode == "L" and image.size == (4, 5)
    pixels = np.asarray(image)
    assert pixels[0, 1] == 0                         # occupied cell at the highest y: top row
    assert np.all(pixels[4] == 254)                  # lowest y row free: bottom row
    assert pixels[2, 2] == 205                       # never observed
    assert set(np.unique(pixels)) == {0, 205, 254}


def test_png_of_simulated_room_shows_wall_at_its_pixel(room_grid):
    pixels = np.asarray(Image.open(io.BytesIO(render_png(room_grid))))
    h, w = room_grid.shape
    assert pixels.shape == (h, w)
    assert set(np.unique(pixels)) == {0, 205, 254}
    # The east wall x = 6 m at y = 3 m: the image column of x, the image row of y (flipped)
    row, col = room_grid.world_to_cell([[5.98, 3.0]])[0]
    assert min(pixels[h - 1 - row, col], pixels[h - 1 - row, col + 1]) == 0
    row, col = room_grid.world_to_cell([[3.0, 3.0]])[0]
    assert pixels[h - 1 - row, col] == 254
    assert pixels[0, 0] == 205


def test_png_overlay_draws_trajectory_in_colour(room_grid):
    path = np.array([[1.5, 1.5], [4.5, 1.5], [4.5, 4.5]])
    pixels = np.asarray(Image.open(io.BytesIO(render_png(room_grid, overlay=path))))
    assert pixels.ndim == 3 and pixels.shape[2] == 3
    row, col = room_grid.world_to_cell([[3.0, 1.5]])[0]
    red = pixels[room_grid.shape[0] - 1 - row - 1: room_grid.shape[0] - row + 1, col]
    assert np.any((red[:, 0] > 200) & (red[:, 1] < 80))


def test_png_scale_mode_shades_continuously():
    lo = np.array([[-4.0, -1.0, 0.0, 1.0, 4.0]], np.float32)
    pixels = np.asarray(Image.open(io.BytesIO(render_png(OccupancyGrid(lo, [0, 0], 1.0), mode="scale"))))
    assert np.all(np.diff(pixels[0].astype(int)) < 0)
    assert pixels[0, 2] in (127, 128)


def test_pgm_is_map_server_p5_and_pillow_reads_it():
    grid = small_grid()
    pgm = render_pgm(grid)
    assert pgm.startswith(b"P5\n")
    assert b"\n4 5\n255\n" in pgm
    np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(pgm))), read_pgm(pgm))
    assert read_pgm(pgm)[0, 1] == 0


def test_map_yaml_fields():
    meta = parse_map_yaml(render_map_yaml(small_grid(), "office.pgm"))
    assert meta.image == "office.pgm"
    assert meta.resolution_m == 0.5
    assert meta.origin == (-1.0, 2.5, 0.0)
    assert not meta.negate and meta.mode.value == "trinary"
    assert (meta.occupied_thresh, meta.free_thresh) == (0.65, 0.196)


def test_pgm_yaml_pair_round_trips(tmp_path, room_grid):
    (tmp_path / "room.pgm").write_bytes(render_pgm(room_grid))
    (tmp_path / "room.yaml").write_text(render_map_yaml(room_grid, "room.pgm"))
    back = read_map_yaml(tmp_path / "room.yaml")
    assert back.shape == room_grid.shape and back.resolution_m == room_grid.resolution_m
    np.testing.assert_allclose(back.origin_xy, room_grid.origin_xy)
    assert render_pgm(back) == render_pgm(room_grid)
    # The same pair from memory, as an upload would arrive
    again = read_map_yaml(io.StringIO(render_map_yaml(room_grid, "room.pgm")), image=render_pgm(room_grid))
    np.testing.assert_array_equal(again.log_odds, back.log_odds)
    assert again.log_odds.max() == MapConfig().log_odds_max


def test_ascii_pgm_with_comments_reads():
    pixels = read_pgm(b"P2\n# a comment\n3 2\n# another\n255\n0 205 254\n254 254 0\n")
    np.testing.assert_array_equal(pixels, [[0, 205, 254], [254, 254, 0]])


def test_bad_map_files_are_refused():
    with pytest.raises(MapFormatError, match="lacks"):
        parse_map_yaml("image: a.pgm\nresolution: 0.05\n")
    with pytest.raises(MapFormatError, match="rotated"):
        parse_map_yaml("image: a.pgm\nresolution: 0.05\norigin: [0, 0, 0.3]\n")
    with pytest.raises(MapFormatError, match="holds only"):
        read_pgm(b"P5\n4 4\n255\n\x00\x00")
    with pytest.raises(MapFormatError):
        read_pgm(b"P6\n1 1\n255\n\x00\x00\x00")
