// Decoders of baked irradiance: AHD lightmap texels and radiance SH (L1, L2).
//
// GLSL twins of the Python references, tested against them on the same data
// (tests/test_glsl_decode.py):
//   uber_decode_ahd          <-> uberbake.encode.ahd.decode_ahd (world-space d)
//   uber_irradiance_sh_l1/l2 <-> uberbake.encode.sh.irradiance_at
// Conventions are those of docs/encoding.md: SH basis order
// [Y00, Y1-1 (y), Y10 (z), Y11 (x), Y2-2 (xy), Y2-1 (yz), Y20, Y21 (xz), Y22],
// no Condon-Shortley phase; SH coefficients are RADIANCE SH (the cosine
// convolution is applied here); AHD stores (A, E_n, d).
//
// Included by name (an include line naming decode.glsl) through uberbake.runtime.glsl.
#ifndef UBER_DECODE_GLSL
#define UBER_DECODE_GLSL

// Decode guard of the H recovery: must equal uberbake.encode.ahd.MIN_COS.
const float UBER_MIN_COS = 0.05;

// Basis constants (uberbake.encode.sh.Y00, Y1, Y2_XY, Y20, Y22).
const float UBER_SH_Y00 = 0.28209479177387814;
const float UBER_SH_Y1 = 0.4886025119029199;
const float UBER_SH_Y2_XY = 1.0925484305920792;
const float UBER_SH_Y20 = 0.31539156525252005;
const float UBER_SH_Y22 = 0.5462742152960396;
// Clamped-cosine convolution per band (pi, 2 pi / 3, pi / 4).
const float UBER_SH_A0 = 3.141592653589793;
const float UBER_SH_A1 = 2.0943951023931953;
const float UBER_SH_A2 = 0.7853981633974483;

// v / |v|, or `fallback` where |v| <= 1e-12 (never NaN).
vec3 uber_normalize_or(vec3 v, vec3 fallback)
{
    float len2 = dot(v, v);
    return len2 > 1e-24 ? v * inversesqrt(len2) : fallback;
}

// Irradiance for the shading normal n_shading from an AHD texel (possibly
// bilinearly filtered):  E = A + H max(0, n'.d),
// H = max(0, E_n - A) / max(n.d, UBER_MIN_COS).
// d is renormalised (zero d means n); n_surface (the unperturbed normal the
// texel was fitted for) and n_shading are renormalised. All vectors share one
// frame (world space for UberBake lightmaps; in tangent space pass
// n_surface = (0, 0, 1)). A zero normal falls back to +Z / n_surface instead
// of producing NaN (the Python reference raises there).
vec3 uber_decode_ahd(vec3 A, vec3 En, vec3 d, vec3 n_surface, vec3 n_shading)
{
    vec3 n = uber_normalize_or(n_surface, vec3(0.0, 0.0, 1.0));
    vec3 np = uber_normalize_or(n_shading, n);
    vec3 dd = uber_normalize_or(d, n);
    float k = max(dot(n, dd), UBER_MIN_COS);
    vec3 H = max(En - A, vec3(0.0)) / k;
    return A + H * max(dot(np, dd), 0.0);
}

// Irradiance of L1 radiance SH at the unit normal n (not renormalised, as in
// sh.irradiance_at), clamped at 0.
vec3 uber_irradiance_sh_l1(vec3 sh[4], vec3 n)
{
    vec3 e = (UBER_SH_A0 * UBER_SH_Y00) * sh[0]
           + (UBER_SH_A1 * UBER_SH_Y1) * (sh[1] * n.y + sh[2] * n.z + sh[3] * n.x);
    return max(e, vec3(0.0));
}

// Irradiance of L2 radiance SH at the unit normal n, clamped at 0.
vec3 uber_irradiance_sh_l2(vec3 sh[9], vec3 n)
{
    vec3 e = (UBER_SH_A0 * UBER_SH_Y00) * sh[0]
           + (UBER_SH_A1 * UBER_SH_Y1) * (sh[1] * n.y + sh[2] * n.z + sh[3] * n.x)
           + UBER_SH_A2 * (UBER_SH_Y2_XY * (sh[4] * (n.x * n.y) + sh[5] * (n.y * n.z) + sh[7] * (n.x * n.z))
                           + UBER_SH_Y20 * sh[6] * (3.0 * n.z * n.z - 1.0)
                           + UBER_SH_Y22 * sh[8] * (n.x * n.x - n.y * n.y));
    return max(e, vec3(0.0));
}

#endif // UBER_DECODE_GLSL
