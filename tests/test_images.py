"""EXR I/O: half-range policy, validation, atomic writes, interop with oiiotool."""
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from uberbake import images
from uberbake.encode import ahd, sh
from uberbake.errors import OutputError

HALF_EPS = 2.0 ** -11          # half's relative rounding bound (normal range)


def rgb(rng, shape=(6, 7), scale=1.0):
    return {f"A.{c}": rng.random(shape) * scale for c in "RGB"}


def test_half_round_trip_within_half_precision(tmp_path):
    rng = np.random.default_rng(20)
    ch = rgb(rng, scale=100.0)
    info = images.write_exr(tmp_path / "a.exr", ch, metadata={"uberbakeEncoding": "ahd"})
    assert info["dtype"] == "half" and info["shape"] == (6, 7)
    back, meta = images.read_exr(tmp_path / "a.exr")
    assert set(back) == set(ch) and meta["uberbakeEncoding"] == "ahd"
    for k in ch:
        assert back[k].dtype == np.float32 and back[k].shape == (6, 7)
        np.testing.assert_allclose(back[k], ch[k], rtol=HALF_EPS, atol=2.0 ** -24)


def test_values_beyond_half_range_fall_back_to_float32(tmp_path):
    rng = np.random.default_rng(21)
    ch = rgb(rng)
    ch["A.R"][2, 3] = 1e6                       # one sun-facing texel
    info = images.write_exr(tmp_path / "hdr.exr", ch)
    assert info["dtype"] == "float" and "65504" in info["reason"]
    back, _ = images.read_exr(tmp_path / "hdr.exr")
    for k in ch:   # float32 storage: far better than half precision
        np.testing.assert_allclose(back[k], ch[k], rtol=1e-7)
    assert back["A.R"][2, 3] == 1e6


def test_tiny_values_fall_back_but_a_few_dark_texels_do_not(tmp_path):
    rng = np.random.default_rng(22)
    tiny = {"E.R": rng.random((5, 5)) * 1e-6}   # whole image below half's normal range
    info = images.write_exr(tmp_path / "tiny.exr", tiny)
    assert info["dtype"] == "float"
    back, _ = images.read_exr(tmp_path / "tiny.exr")
    np.testing.assert_allclose(back["E.R"], tiny["E.R"], rtol=1e-6)
    mixed = {"E.R": rng.random((5, 5)) + 0.5}
    mixed["E.R"][0, 0] = 1e-7                   # near-black corner: negligible energy
    info = images.write_exr(tmp_path / "mixed.exr", mixed)
    assert info["dtype"] == "half" and info["half_rel_error"] <= HALF_EPS
    back, _ = images.read_exr(tmp_path / "mixed.exr")
    assert abs(back["E.R"][0, 0] - 1e-7) < 2.0 ** -25    # half subnormal spacing / 2
    # half=False always writes float
    assert images.write_exr(tmp_path / "f.exr", rgb(rng), half=False)["dtype"] == "float"


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_raises_naming_the_image_and_writes_nothing(tmp_path, bad):
    ch = rgb(np.random.default_rng(23))
    ch["A.G"][1, 1] = bad
    path = tmp_path / "bad.exr"
    with pytest.raises(ValueError, match=r"bad\.exr.*'A\.G'"):
        images.write_exr(path, ch)
    assert os.listdir(tmp_path) == []


def test_shape_and_metadata_validation(tmp_path):
    rng = np.random.default_rng(24)
    with pytest.raises(ValueError, match="shape"):
        images.write_exr(tmp_path / "s.exr", {"R": np.zeros((2, 3)), "G": np.zeros((3, 2))})
    with pytest.raises(ValueError):
        images.write_exr(tmp_path / "s.exr", {"R": np.zeros((2, 3, 1))})
    with pytest.raises(ValueError):
        images.write_exr(tmp_path / "s.exr", {})
    with pytest.raises(ValueError, match="reserved"):
        images.write_exr(tmp_path / "s.exr", rgb(rng), metadata={"compression": "x"})
    with pytest.raises(ValueError):
        images.write_exr(tmp_path / "s.exr", rgb(rng), metadata={"x": [1, 2]})
    assert os.listdir(tmp_path) == []
    info = images.write_exr(tmp_path / "m.exr", rgb(rng),
                            metadata={"s": "text", "i": 7, "f": 0.25, "b": True})
    _, meta = images.read_exr(info["path"])
    assert meta == {"s": "text", "i": 7, "f": 0.25, "b": 1}


def test_failure_mid_write_leaves_no_file_and_keeps_the_old_one(tmp_path, monkeypatch):
    import OpenEXR

    rng = np.random.default_rng(25)
    path = tmp_path / "x.exr"
    images.write_exr(path, {"R": np.ones((4, 4))})
    before = path.read_bytes()

    class Exploding:
        def __init__(self, header, channels):
            pass

        def write(self, filename):
            with open(filename, "wb") as f:
                f.write(b"\x76\x2f\x31\x01 partial")
            raise RuntimeError("disk full")

    monkeypatch.setattr(OpenEXR, "File", Exploding)
    with pytest.raises(OutputError, match="disk full"):
        images.write_exr(path, rgb(rng))
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["x.exr"]          # no temp file left
    with pytest.raises(OutputError):
        images.write_exr(tmp_path / "new.exr", rgb(rng))
    assert sorted(os.listdir(tmp_path)) == ["x.exr"]


def test_read_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        images.read_exr(tmp_path / "missing.exr")
    junk = tmp_path / "junk.exr"
    junk.write_bytes(b"not an exr")
    with pytest.raises(ValueError, match="junk.exr"):
        images.read_exr(junk)


def _oiiotool():
    exe = os.path.join(os.path.dirname(sys.executable), "oiiotool")
    return exe if os.path.exists(exe) else shutil.which("oiiotool")


def test_ahd_and_sh_images_readable_by_oiiotool(tmp_path):
    rng = np.random.default_rng(26)
    n = rng.normal(size=(4, 6, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    L = rng.normal(size=(4, 6, 4, 3)) * 0.1
    L[..., 0, :] += 1.0
    enc = ahd.fit_ahd(L, n, tangents=rng.normal(size=(4, 6, 3)))
    p_ahd = tmp_path / "lm_ahd.exr"
    images.write_exr(p_ahd, ahd.ahd_to_channels(enc),
                     metadata={"uberbakeEncoding": "ahd", "uberbakeFrame": enc.frame})
    p_sh = tmp_path / "lm_sh.exr"
    images.write_exr(p_sh, sh.sh_to_channels(L), metadata={"uberbakeEncoding": "sh"})
    back, meta = images.read_exr(p_ahd)
    dec = ahd.ahd_from_channels(back, frame=meta["uberbakeFrame"])
    np.testing.assert_allclose(dec.irradiance_n, enc.irradiance_n, rtol=HALF_EPS)
    np.testing.assert_allclose(sh.sh_from_channels(images.read_exr(p_sh)[0]), L,
                               rtol=HALF_EPS, atol=2.0 ** -24)
    exe = _oiiotool()
    if exe is None:
        pytest.skip("oiiotool not installed (ships with the OpenImageIO wheel)")
    for path, names in [(p_ahd, ahd.AHD_CHANNELS), (p_sh, sh.sh_channel_names(1))]:
        out = subprocess.run([exe, "--info", "-v", str(path)], capture_output=True,
                             text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        assert "6 x    4" in out.stdout and "half" in out.stdout
        listed = out.stdout.split("channel list:")[1].splitlines()[0]
        listed = {c.strip().split(" ")[0] for c in listed.split(",")}
        assert listed == set(names), listed


def test_ahd_in_half_decodes_at_n_within_half_precision_even_for_grazing_light(tmp_path):
    # Grazing lights give the largest H recovery gain 1 / (n.d); half storage of
    # A, E_n and d must still decode E(n) to ~1e-3.
    rng = np.random.default_rng(27)
    shape = (8, 8)
    n = np.broadcast_to([0.0, 0.0, 1.0], shape + (3,))
    az = rng.uniform(0, 2 * np.pi, shape)
    el = np.radians(rng.uniform(-5, 30, shape))          # some below the horizon
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
    L = sh.sh_from_direction(d, rng.uniform(1, 10, shape + (1,)) * np.ones(3))
    L[..., 0, :] += 0.05
    enc = ahd.fit_ahd(L, n, tangents=np.broadcast_to([1.0, 0, 0], shape + (3,)))
    info = images.write_exr(tmp_path / "g.exr", ahd.ahd_to_channels(enc))
    assert info["dtype"] == "half"
    dec = ahd.ahd_from_channels(images.read_exr(tmp_path / "g.exr")[0], frame="tangent")
    got = ahd.decode_ahd(dec, np.array([0.0, 0, 1]))
    expected = sh.irradiance_at(L, n)
    np.testing.assert_allclose(got, expected, rtol=2e-3)
