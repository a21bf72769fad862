"""``fleet replay --plot`` and ``--gif`` read back with Pillow: size, frames, and each robot's
colour along its path (at the pixels where the drawing code says it drew the path)."""
from __future__ import annotations

from PIL import Image

from recordings.model import load
from recordings.plot import animate_run, plot_run
from recordings.style import robot_rgb


def _near(img: Image.Image, xy: tuple[float, float], rgb: tuple[int, int, int], radius: int, tol: int) -> bool:
    x0, y0 = int(round(xy[0])), int(round(xy[1]))
    w, h = img.size
    for dx in range(-radius, radius + 1):
        for dy in range(-radius, radius + 1):
            x, y = x0 + dx, y0 + dy
            if 0 <= x < w and 0 <= y < h:
                p = img.getpixel((x, y))
                if max(abs(p[i] - rgb[i]) for i in range(3)) <= tol:
                    return True
    return False


def _share_found(img, points, rgb, radius=2, tol=30) -> float:
    return sum(_near(img, p, rgb, radius, tol) for p in points) / len(points)


def test_plot_has_the_size_asked_and_every_robots_path_in_its_colour(n4_beta, tmp_path, fleet):
    out = tmp_path / "run.png"
    r = fleet("replay", n4_beta, "--plot", out, "--size", "720x640")
    assert r.rc == 0, r.err
    img = Image.open(out).convert("RGB")
    assert img.size == (720, 640)
    rec = load(n4_beta)
    drawn = plot_run(rec, tmp_path / "again.png", (720, 640))  # same layout: where the paths are
    assert Image.open(tmp_path / "again.png").convert("RGB").tobytes() == img.tobytes()
    for rid in rec.roster:
        pts = drawn.path_pixels[rid]
        assert len(pts) >= 3
        assert _share_found(img, pts, robot_rgb(rid)) >= 0.7, f"MR{rid}'s path colour missing"
    # and not everywhere: robot 1's colour is absent from robot 4's path far from robot 1's
    far = [p for p in drawn.path_pixels[4]
           if min(abs(p[0] - q[0]) + abs(p[1] - q[1]) for q in drawn.path_pixels[1]) > 40]
    assert far and _share_found(img, far, robot_rgb(1)) < 0.2


def test_gif_has_one_frame_per_tick_and_the_robots_where_they_were(n3_alpha, tmp_path, fleet):
    out = tmp_path / "run.gif"
    r = fleet("replay", n3_alpha, "--gif", out, "--size", "360x360", "--fps", "10")
    assert r.rc == 0, r.err
    rec = load(n3_alpha)
    assert len(rec.ticks) > 10
    gif = Image.open(out)
    assert gif.size == (360, 360)
    assert abs(gif.n_frames - (len(rec.ticks) + 1)) <= 1
    drawn = animate_run(rec, tmp_path / "again.gif", (360, 360), 10)
    assert drawn.frames == len(rec.ticks) + 1
    gif.seek(0)
    first = gif.convert("RGB")
    gif.seek(gif.n_frames - 1)
    last = gif.convert("RGB")
    for rid in rec.roster:
        track = drawn.path_pixels[rid]
        assert _near(first, track[0], robot_rgb(rid), 2, 40), f"MR{rid} not at its start in frame 0"
        assert _near(last, track[-1], robot_rgb(rid), 2, 40), f"MR{rid} not at its end in the last frame"
        others = [q for j, t in drawn.path_pixels.items() if j != rid for q in t]
        own = [p for p in set(track) if all(abs(p[0] - q[0]) + abs(p[1] - q[1]) > 8 for q in others)]
        assert own, f"MR{rid}'s trail lies entirely under others'"
        assert _share_found(last, own, robot_rgb(rid), 2, 40) >= 0.8, f"MR{rid}'s trail missing"


def test_bad_size_is_exit_2(n4_beta, tmp_path, fleet):
    r = fleet("replay", n4_beta, "--plot", tmp_path / "x.png", "--size", "big")
    assert r.rc == 2 and "--size" in r.err
