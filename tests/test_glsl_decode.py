"""runtime_glsl/decode.glsl against the Python decoders on the same float32 data.

A compute shader (decode_test.comp.glsl) decodes random records, degenerate
ones included (zero light, d perpendicular to n, d = 0, d = -n, HDR 1e6,
negative SH lobes, grazing shading normals); the reference is
``uberbake.encode.ahd.decode_ahd`` / ``uberbake.encode.sh.irradiance_at``
(float64) evaluated on the *same float32 inputs*.

Tolerance (float32 rounding): per channel
``|E_glsl - E_py| <= RTOL * scale`` with ``RTOL = 16 * 2**-23`` (1.9e-6) and
``scale`` the magnitude of the terms the decode adds (AHD: ``|A| + (|A| + |E_n|)
/ max(n.d, min_cos)``; SH: the sum of |convolved term|). float32 evaluation
of a few products, one inverse square root per vector and one division
errs by a few ulp of ``scale`` (measured on Mesa llvmpipe: at most 2.1 ulp
for AHD, 1.6 for SH); 16 ulp leaves room for fused multiply-adds and a less
exact ``inversesqrt`` on other drivers, while a wrong constant (1e-5 relative
or more) or a wrong basis order fails by orders of magnitude.
"""
from __future__ import annotations

import numpy as np
import pytest

from uberbake.encode import ahd as ahd_mod
from uberbake.encode import decode_channels
from uberbake.encode import sh as sh_mod

RTOL = 16 * 2.0 ** -23




def run_harness(ctx, define: str, records: np.ndarray) -> np.ndarray:
    """Decode float32 records (n, stride) with decode_test.comp.glsl -> (n, 3) float32."""
    from uberbake.runtime import glsl

    cs = glsl.compute_shader(ctx, "decode_test.comp.glsl", {define: None})
    rec = np.ascontiguousarray(records, np.float32)
    n = rec.shape[0]
    bin_ = ctx.buffer(rec.tobytes())
    bout = ctx.buffer(reserve=n * 12)
    bin_.bind_to_storage_buffer(0)
    bout.bind_to_storage_buffer(1)
    cs["n_records"] = n
    cs.run(group_x=(n + 63) // 64)
    out = np.frombuffer(bout.read(), np.float32).reshape(n, 3).copy()
    for o in (bin_, bout, cs):
        o.release()
    return out


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def ahd_records(rng, n=4000):
    """(n, 15) float32 AHD records: random plus every degenerate case."""
    nrm = unit(rng.normal(size=(n, 3)))
    # Fitted-like texels: d near n's hemisphere, A, En >= 0, En >= A mostly.
    d = unit(rng.normal(size=(n, 3)))
    d = np.where(np.sum(d * nrm, 1, keepdims=True) < 0, -d, d)
    d *= rng.uniform(0.3, 1.0, (n, 1))                      # filtered: shortened d
    A = rng.uniform(0, 2, (n, 3)) * rng.uniform(0, 1, (n, 1))
    En = A + rng.uniform(0, 3, (n, 3))
    npert = unit(nrm + 0.7 * rng.normal(size=(n, 3)))
    q = n // 10
    # Degenerate blocks.
    A[:q], En[:q] = 0.0, 0.0                                 # zero light
    d[q:2 * q] = unit(np.cross(nrm[q:2 * q], rng.normal(size=(q, 3))))  # d perpendicular to n
    d[2 * q:3 * q] = 0.0                                     # zero d -> n
    d[3 * q:4 * q] = -nrm[3 * q:4 * q]                       # d = -n
    A[4 * q:5 * q] *= 1e6                                    # HDR
    En[4 * q:5 * q] = A[4 * q:5 * q] + rng.uniform(0, 1e6, (q, 3))
    En[5 * q:6 * q] = A[5 * q:6 * q] * rng.uniform(0, 1, (q, 3))   # E_n < A (foreign data)
    npert[6 * q:7 * q] = nrm[6 * q:7 * q]                    # unperturbed shading
    npert[7 * q:8 * q] = -nrm[7 * q:8 * q]                   # shading normal behind
    npert[8 * q:9 * q] *= 37.0                               # unnormalised inputs
    nrm[8 * q:9 * q] *= 0.01
    return np.concatenate([A, En, d, nrm, npert], 1).astype(np.float32)


def test_ahd_matches_python(ctx):
    rng = np.random.default_rng(7)
    rec = ahd_records(rng)
    got = run_harness(ctx, "UBER_TEST_AHD", rec).astype(np.float64)
    r = rec.astype(np.float64)
    A, En, d, n, npert = (r[:, 3 * i:3 * i + 3] for i in range(5))
    ref = ahd_mod.decode_ahd(ahd_mod.AHD(A, En, d, "world"), npert, n)
    # Same answer through the channel-level API the query uses.
    names = ahd_mod.AHD_CHANNELS
    ref2 = decode_channels("ahd", names, np.concatenate([A, En, d], 1), npert, n)
    np.testing.assert_array_equal(ref, ref2)
    dn = np.linalg.norm(d, axis=1, keepdims=True)
    k = np.sum(unit(n) * np.where(dn > 1e-12, d / np.maximum(dn, 1e-30), unit(n)), 1, keepdims=True)
    scale = np.abs(A) + (np.abs(A) + np.abs(En)) / np.maximum(k, ahd_mod.MIN_COS)
    err = np.abs(got - ref)
    assert np.all(np.isfinite(got))
    worst = int(np.argmax((err / np.maximum(scale, 1e-30)).max(1)))
    assert np.all(err <= RTOL * scale + 1e-30), (
        f"record {worst}: inputs {rec[worst]}, glsl {got[worst]}, python {ref[worst]}, "
        f"rel err {(err / scale)[worst]}")
    # The degenerate blocks decode to what the model says.
    q = len(rec) // 10
    assert np.all(got[:q] == 0.0)                                  # zero light
    # Shading normal behind d's plane (d in n's hemisphere): E = A exactly.
    np.testing.assert_array_equal(got[7 * q:8 * q], A[7 * q:8 * q].astype(np.float32))


def test_ahd_unperturbed_returns_en(ctx):
    """n' = n and n.d >= min_cos: the decode is E_n exactly (the filtered quantity)."""
    rng = np.random.default_rng(3)
    n = 512
    nrm = unit(rng.normal(size=(n, 3)))
    d = unit(rng.normal(size=(n, 3)))
    k = np.sum(d * nrm, 1, keepdims=True)
    d = unit(np.where(k < 0.2, d + (0.2 - k + 0.1) * nrm, d))
    A = rng.uniform(0, 1, (n, 3))
    En = A + rng.uniform(0, 1, (n, 3))
    rec = np.concatenate([A, En, d, nrm, nrm], 1).astype(np.float32)
    got = run_harness(ctx, "UBER_TEST_AHD", rec)
    np.testing.assert_allclose(got, rec[:, 3:6], rtol=RTOL, atol=RTOL * 3)


def test_ahd_zero_normals_stay_finite(ctx):
    """Zero normals (Python raises): GLSL falls back, never NaN."""
    rec = np.zeros((4, 15), np.float32)
    rec[:, 0:3] = 0.5
    rec[:, 3:6] = 2.0
    rec[1, 6:9] = (0, 0, 1)
    rec[2, 9:12] = (0, 1, 0)
    rec[3, 12:15] = (1, 0, 0)
    got = run_harness(ctx, "UBER_TEST_AHD", rec)
    assert np.all(np.isfinite(got)) and np.all(got >= 0.5 - 1e-6)


def sh_records(rng, order, n=4000):
    nc = (order + 1) ** 2
    nrm = unit(rng.normal(size=(n, 3)))
    coeffs = rng.normal(size=(n, nc, 3))                       # negative lobes included
    q = n // 8
    coeffs[:q] = 0.0                                           # zero light
    coeffs[q:2 * q] *= 1e6                                     # HDR
    coeffs[2 * q:3 * q, 0] = -np.abs(coeffs[2 * q:3 * q, 0])   # negative DC: clamps to 0
    coeffs[3 * q:4 * q, 1:] = 0.0                              # constant radiance
    axes = np.eye(3)[rng.integers(0, 3, q)] * rng.choice([-1.0, 1.0], (q, 1))
    nrm[4 * q:5 * q] = axes                                    # axis normals: basis order
    return np.concatenate([coeffs.reshape(n, -1), nrm], 1).astype(np.float32), nc


@pytest.mark.parametrize("order", [1, 2])
def test_sh_matches_python(ctx, order):
    rng = np.random.default_rng(11 + order)
    rec, nc = sh_records(rng, order)
    got = run_harness(ctx, f"UBER_TEST_SH_L{order}", rec).astype(np.float64)
    r = rec.astype(np.float64)
    coeffs = r[:, :3 * nc].reshape(-1, nc, 3)
    n = r[:, 3 * nc:]
    ref = sh_mod.irradiance_at(coeffs, n)
    names = sh_mod.sh_channel_names(order)
    ref2 = decode_channels("sh", names, r[:, :3 * nc].reshape(-1, nc, 3).reshape(len(r), -1), n, n)
    np.testing.assert_allclose(ref, ref2, rtol=1e-12, atol=1e-12)
    terms = sh_mod.irradiance_sh(coeffs) * sh_mod.sh_basis(n, order)[:, :, None]
    scale = np.abs(terms).sum(1)
    err = np.abs(got - ref)
    worst = int(np.argmax((err / np.maximum(scale, 1e-30)).max(1)))
    assert np.all(np.isfinite(got))
    assert np.all(err <= RTOL * scale + 1e-30), (
        f"record {worst}: glsl {got[worst]}, python {ref[worst]}, scale {scale[worst]}")
    q = len(rec) // 8
    assert np.all(got[:q] == 0.0) and np.all(got[2 * q:3 * q] >= 0.0)
    # Constant radiance L: E = pi L_0 Y00 (= pi L for L_0 = 2 sqrt(pi) L).
    np.testing.assert_allclose(got[3 * q:4 * q], np.maximum(np.pi * sh_mod.Y00 * coeffs[3 * q:4 * q, 0], 0),
                               rtol=RTOL, atol=RTOL * np.abs(coeffs[3 * q:4 * q, 0]).max())


def test_min_cos_matches_python():
    from uberbake import runtime_glsl

    text = runtime_glsl.load("decode.glsl")
    line = next(ln for ln in text.splitlines() if "const float UBER_MIN_COS" in ln)
    assert float(line.split("=")[1].strip(" ;")) == ahd_mod.MIN_COS
    for name, value in [("UBER_SH_Y00", sh_mod.Y00), ("UBER_SH_Y1", sh_mod.Y1), ("UBER_SH_Y2_XY", sh_mod.Y2_XY),
                        ("UBER_SH_Y20", sh_mod.Y20), ("UBER_SH_Y22", sh_mod.Y22), ("UBER_SH_A0", sh_mod.BAND_CONV[0]),
                        ("UBER_SH_A1", sh_mod.BAND_CONV[1]), ("UBER_SH_A2", sh_mod.BAND_CONV[2])]:
        ln = next(ln for ln in text.splitlines() if f"const float {name} " in ln)
        assert float(ln.split("=")[1].strip(" ;")) == pytest.approx(value, rel=1e-15), name


def test_error_names_file_and_line(ctx):
    """A driver error inside an included file is reported as decode.glsl:<its line>."""
    from uberbake import runtime_glsl
    from uberbake.runtime import glsl

    text = runtime_glsl.load("decode.glsl").splitlines()
    line = next(i for i, ln in enumerate(text, 1) if "const float UBER_SH_A1" in ln)
    with pytest.raises(glsl.GLSLError) as info:
        glsl.compute_shader(ctx, "decode_test.comp.glsl", {"UBER_TEST_SH_L1": None, "UBER_SH_A1": "x +"})
    assert f"decode.glsl:{line}:" in str(info.value)
    assert info.value.file == "decode.glsl"
    with pytest.raises(glsl.GLSLError) as info:
        glsl.compute_shader(ctx, "decode_test.comp.glsl", {})     # #error of the harness itself
    main = runtime_glsl.load("decode_test.comp.glsl").splitlines()
    err_line = next(i for i, ln in enumerate(main, 1) if ln.startswith("#error"))
    assert f"decode_test.comp.glsl:{err_line}:" in str(info.value)
    with pytest.raises(glsl.GLSLError, match="no such GLSL file"):
        glsl.build_source("no_such_file.glsl")
