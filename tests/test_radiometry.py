"""UsdLux radiance of every light kind against values worked out by hand from the UsdLux
schema text (pxr/pluginfo/usdLux/resources/usdLux/schema.usda, inputs:normalize)."""
import math

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux

from uberbake.usd_io import lights as lux
from uberbake.usd_io.read import read_stage

COLOR = (1.0, 0.5, 0.25)


def _light(stage, cls, path, intensity=10.0, exposure=1.0, normalize=True, scale=None, rotate_x=None, **inputs):
    L = cls.Define(stage, path)
    api = UsdLux.LightAPI(L.GetPrim())
    api.CreateIntensityAttr(intensity)
    api.CreateExposureAttr(exposure)
    api.CreateColorAttr(Gf.Vec3f(*COLOR))
    api.CreateNormalizeAttr(normalize)
    for k, v in inputs.items():
        L.GetPrim().GetAttribute(f"inputs:{k}").Set(v)
    x = UsdGeom.Xformable(L.GetPrim())
    x.AddTranslateOp().Set(Gf.Vec3d(1, 2, 3))
    if rotate_x is not None:
        x.AddRotateXOp().Set(rotate_x)
    if scale is not None:
        x.AddScaleOp().Set(Gf.Vec3f(*scale))
    return L


@pytest.fixture
def stage():
    return Usd.Stage.CreateInMemory()


def radiances(stage):
    return {L.path: L for L in read_stage(stage).lights}


BASE = 10.0 * 2.0 ** 1.0 * np.array(COLOR)   # intensity * 2^exposure * color


def test_rect(stage):
    _light(stage, UsdLux.RectLight, "/N", width=2.0, height=3.0, scale=(2, 0.5, 7), rotate_x=30.0)
    _light(stage, UsdLux.RectLight, "/Off", normalize=False, width=2.0, height=3.0, scale=(2, 0.5, 7))
    r = radiances(stage)
    # world area = (2*2) * (3*0.5) = 6; z scale does not change a planar light's area
    np.testing.assert_allclose(r["/N"].radiance, BASE / 6.0, rtol=1e-6)
    np.testing.assert_allclose(r["/Off"].radiance, BASE, rtol=1e-6)
    assert (r["/N"].kind, r["/N"].width, r["/N"].height) == ("rect", 2.0, 3.0)
    np.testing.assert_allclose(r["/N"].world_from_light[3, :3], [1, 2, 3])


def test_disk(stage):
    _light(stage, UsdLux.DiskLight, "/D", radius=0.5, scale=(3, 3, 1), rotate_x=90.0)
    _light(stage, UsdLux.DiskLight, "/E", radius=1.0, scale=(2, 0.5, 1))
    r = radiances(stage)
    np.testing.assert_allclose(r["/D"].radiance, BASE / (math.pi * 0.25 * 9.0), rtol=1e-6)
    np.testing.assert_allclose(r["/E"].radiance, BASE / (math.pi * 2.0 * 0.5), rtol=1e-6)   # ellipse pi a b


def test_sphere_uniform_and_spheroid(stage):
    _light(stage, UsdLux.SphereLight, "/S", radius=2.0, scale=(3, 3, 3))
    _light(stage, UsdLux.SphereLight, "/P", radius=1.0, scale=(1, 1, 2))
    r = radiances(stage)
    np.testing.assert_allclose(r["/S"].radiance, BASE / (4 * math.pi * 36.0), rtol=1e-6)
    # prolate spheroid, polar a = 2, equatorial b = 1: S = 2 pi b^2 (1 + a/(b e) asin e)
    e = math.sqrt(1 - 1 / 4.0)
    area = 2 * math.pi * (1 + 2.0 / e * math.asin(e))
    np.testing.assert_allclose(r["/P"].radiance, BASE / area, rtol=1e-9)


def test_cylinder_side_area_without_caps(stage):
    _light(stage, UsdLux.CylinderLight, "/C", radius=0.5, length=4.0, scale=(2, 1, 1))
    _light(stage, UsdLux.CylinderLight, "/R", radius=0.5, length=4.0, scale=(1, 2, 2))
    _light(stage, UsdLux.CylinderLight, "/O", radius=1.0, length=1.0, scale=(1, 2, 1))  # elliptic section
    r = radiances(stage)
    np.testing.assert_allclose(r["/C"].radiance, BASE / (2 * math.pi * 0.5 * 8.0), rtol=1e-6)
    np.testing.assert_allclose(r["/R"].radiance, BASE / (2 * math.pi * 1.0 * 4.0), rtol=1e-6)
    # ellipse a=2, b=1: perimeter 9.688448220547675 (complete elliptic integral, tabulated)
    np.testing.assert_allclose(r["/O"].radiance, BASE / 9.688448220547675, rtol=1e-7)


def test_distant_all_angle_branches(stage):
    _light(stage, UsdLux.DistantLight, "/A", angle=10.0)
    _light(stage, UsdLux.DistantLight, "/Zero", angle=0.0)
    _light(stage, UsdLux.DistantLight, "/Wide", angle=200.0)
    _light(stage, UsdLux.DistantLight, "/Off", angle=10.0, normalize=False)
    _light(stage, UsdLux.DistantLight, "/Scaled", angle=10.0, scale=(5, 5, 5))  # transform ignored
    r = radiances(stage)
    s5 = math.sin(math.radians(5.0)) ** 2
    np.testing.assert_allclose(r["/A"].radiance, BASE / (math.pi * s5), rtol=1e-6)
    np.testing.assert_allclose(r["/Scaled"].radiance, BASE / (math.pi * s5), rtol=1e-6)
    np.testing.assert_allclose(r["/Zero"].radiance, BASE, rtol=1e-6)
    s100 = math.sin(math.radians(100.0)) ** 2
    np.testing.assert_allclose(r["/Wide"].radiance, BASE / ((2 - s100) * math.pi), rtol=1e-6)
    np.testing.assert_allclose(r["/Off"].radiance, BASE, rtol=1e-6)
    assert r["/A"].angle == pytest.approx(10.0)
    # normalized distant light: illuminance at normal incidence ~ intensity (small-angle limit)
    E = r["/A"].radiance * math.pi * s5   # E = L * pi sin^2(theta) for a uniform disc of half-angle theta
    np.testing.assert_allclose(E, BASE, rtol=1e-6)


def test_dome_ignores_normalize_and_texture(stage, tmp_path):
    _light(stage, UsdLux.DomeLight, "/Dome", scale=(100, 100, 100))
    stage.GetPrimAtPath("/Dome").GetAttribute("inputs:texture:file").Set(Sdf.AssetPath(str(tmp_path / "sky.exr")))
    (tmp_path / "sky.exr").write_bytes(b"")
    r = radiances(stage)
    np.testing.assert_allclose(r["/Dome"].radiance, BASE, rtol=1e-6)
    assert r["/Dome"].kind == "dome" and r["/Dome"].texture == str(tmp_path / "sky.exr")


def _kim_blackbody(T):
    """Independent reference: Planckian locus (Kim et al. cubic fit) -> XYZ (Y=1) -> linear Rec.709."""
    t = 1000.0 / T
    if T < 4000:
        x = -0.2661239 * t**3 - 0.2343580 * t**2 + 0.8776956 * t + 0.179910
        y = -0.9549476 * x**3 - 1.37418593 * x**2 + 2.09137015 * x - 0.16748867
    else:
        x = -3.0258469 * t**3 + 2.1070379 * t**2 + 0.2226347 * t + 0.240390
        y = 3.0817580 * x**3 - 5.87338670 * x**2 + 3.75112997 * x - 0.37001483
    xyz = np.array([x / y, 1.0, (1 - x - y) / y])
    m = np.array([[3.2404542, -1.5371385, -0.4985314], [-0.9692660, 1.8760108, 0.0415560],
                  [0.0556434, -0.2040259, 1.0572252]])
    return m @ xyz


@pytest.mark.parametrize("T", [3000.0, 5000.0, 6500.0, 9000.0])
def test_color_temperature(stage, T):
    L = _light(stage, UsdLux.SphereLight, "/S", normalize=False)
    api = UsdLux.LightAPI(L.GetPrim())
    api.CreateEnableColorTemperatureAttr(True)
    api.CreateColorTemperatureAttr(T)
    _light(stage, UsdLux.SphereLight, "/Disabled", normalize=False).GetPrim().GetAttribute(
        "inputs:colorTemperature").Set(T)
    r = radiances(stage)
    bb = r["/S"].radiance / BASE
    # luminance-normalised (Rec.709 Y = 1) and the Planckian chromaticity to 0.5%
    assert float(bb @ [0.2126, 0.7152, 0.0722]) == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_allclose(bb, _kim_blackbody(T), rtol=5e-3)
    np.testing.assert_allclose(r["/Disabled"].radiance, BASE, rtol=1e-6)


def test_shaping_and_defaults(stage):
    L = _light(stage, UsdLux.SphereLight, "/Spot", normalize=False)
    sh = UsdLux.ShapingAPI.Apply(L.GetPrim())
    sh.CreateShapingConeAngleAttr(30.0)
    sh.CreateShapingConeSoftnessAttr(0.25)
    sh.CreateShapingFocusAttr(2.0)
    sh.CreateShapingFocusTintAttr(Gf.Vec3f(0.1, 0.2, 0.3))
    UsdLux.SphereLight.Define(stage, "/Plain")
    r = radiances(stage)
    s = r["/Spot"]
    assert (s.shaping_cone_angle, s.shaping_cone_softness, s.shaping_focus) == (30.0, 0.25, 2.0)
    np.testing.assert_allclose(s.shaping_focus_tint, [0.1, 0.2, 0.3], rtol=1e-6)
    p = r["/Plain"]
    assert p.shaping_cone_angle == 180.0 and p.diffuse == 1.0
    np.testing.assert_allclose(p.radiance, [1, 1, 1])     # intensity 1, exposure 0, white, no normalize
    assert p.radius == 0.5


def test_area_helpers_closed_forms():
    M = np.eye(4)
    assert lux.ellipsoid_area(1, 1, 1) == pytest.approx(4 * math.pi)
    # oblate spheroid a = b = 2, c = 1: 2 pi a^2 + pi c^2/e ln((1+e)/(1-e))
    e = math.sqrt(1 - 1 / 4.0)
    oblate = 2 * math.pi * 4 + math.pi / e * math.log((1 + e) / (1 - e))
    assert lux.ellipsoid_area(2, 2, 1) == pytest.approx(oblate, rel=1e-12)
    assert lux.ellipsoid_area(2, 1, 0) == pytest.approx(2 * math.pi * 2)   # flat: both faces of an ellipse
    assert lux.ellipse_perimeter(1, 1) == pytest.approx(2 * math.pi)
    shear = np.eye(4)
    shear[1, 0] = 1.0   # local y -> world (1, 1, 0): the rect becomes a parallelogram of the same area
    assert lux.rect_area(2, 3, shear) == pytest.approx(6.0)
    assert lux.cylinder_area(1.0, 2.0, shear) == pytest.approx(4 * math.pi, rel=1e-9)   # sheared along the axis
    assert lux.distant_size_factor(0.0) == 1.0
    assert lux.disk_area(1.0, M) == pytest.approx(math.pi)


def test_sphere_area_of_a_similarity_skips_the_svd_and_agrees_with_it(monkeypatch):
    """A rotation times a uniform scale gives 4 pi (r s)^2 without an SVD; anything else (a
    non-uniform scale, a shear) still goes through the singular values."""
    rng = np.random.default_rng(4)
    svd = np.linalg.svd
    calls = []
    monkeypatch.setattr(np.linalg, "svd", lambda *a, **k: (calls.append(1), svd(*a, **k))[1])
    for _ in range(50):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        s = 10 ** rng.uniform(-3, 3)
        M = np.eye(4)
        M[:3, :3] = q * s
        M[3, :3] = rng.normal(size=3) * 100
        assert lux.sphere_area(0.7, M) == pytest.approx(4 * math.pi * (0.7 * s) ** 2, rel=1e-12)
    assert not calls
    M = np.eye(4)
    M[:3, :3] = np.diag([1.0, 1.0, 1.0 + 1e-9])          # off by more than the 1e-12 tolerance
    assert lux.sphere_area(1.0, M) == pytest.approx(lux.ellipsoid_area(1.0, 1.0, 1.0 + 1e-9), rel=1e-12)
    assert len(calls) == 1
