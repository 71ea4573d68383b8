// Preview renderer, fragment stage: outgoing diffuse radiance
//     L = albedo / pi * E + emissive
// with E decoded from the bilinearly filtered lightmap (GL_LINEAR on a
// sampler2DArray, one layer per page, clamp to edge: the pixel-centre
// convention of uberbake.query.bilinear). uberbake/runtime/preview.py.
//
// Variants: UBER_ENCODING_AHD, or UBER_ENCODING_SH with UBER_SH_COEFFS = 4 | 9;
// UBER_PREVIEW_COVERAGE writes front-face coverage instead of radiance.
// Triangles without a lightmap (page < 0) get E = the probes' irradiance,
// interpolated from their corners (0 for meshes no grid lights) + unlit_irradiance;
// back faces (clockwise on screen) are black.
#include "decode.glsl"

#if defined(UBER_ENCODING_AHD)
uniform sampler2DArray lm_a;    // A.R A.G A.B
uniform sampler2DArray lm_en;   // En.R En.G En.B
uniform sampler2DArray lm_d;    // D.X D.Y D.Z (world space)
#elif defined(UBER_ENCODING_SH)
uniform sampler2DArray lm_sh[UBER_SH_COEFFS];   // SH<c>.R/G/B, radiance SH
#else
#error "define UBER_ENCODING_AHD or UBER_ENCODING_SH"
#endif

uniform vec3 unlit_irradiance;

in vec3 v_normal;
in vec2 v_uv;
flat in int v_page;
flat in vec3 v_albedo;
flat in vec3 v_emissive;
in vec3 v_irradiance;

out vec4 f_radiance;

const float UBER_INV_PI = 0.3183098861837907;

vec3 lightmap_irradiance(vec3 n)
{
    vec3 uvw = vec3(v_uv, float(v_page));
#if defined(UBER_ENCODING_AHD)
    vec3 A = texture(lm_a, uvw).rgb;
    vec3 En = texture(lm_en, uvw).rgb;
    vec3 d = texture(lm_d, uvw).rgb;
    // No normal map: the shading normal is the surface normal.
    return uber_decode_ahd(A, En, d, n, n);
#else
#if UBER_SH_COEFFS == 9
    vec3 sh[9];
    for (int c = 0; c < 9; ++c)
        sh[c] = texture(lm_sh[c], uvw).rgb;
    return uber_irradiance_sh_l2(sh, n);
#else
    vec3 sh[4];
    for (int c = 0; c < 4; ++c)
        sh[c] = texture(lm_sh[c], uvw).rgb;
    return uber_irradiance_sh_l1(sh, n);
#endif
#endif
}

void main()
{
#ifdef UBER_PREVIEW_COVERAGE
    // Coverage pass of the automatic camera: 1 where a front face is visible.
    f_radiance = vec4(gl_FrontFacing ? 1.0 : 0.0, 0.0, 0.0, 1.0);
    return;
#endif
    if (!gl_FrontFacing) {
        f_radiance = vec4(0.0, 0.0, 0.0, 1.0);
        return;
    }
    vec3 n = uber_normalize_or(v_normal, vec3(0.0, 0.0, 1.0));
    vec3 E = v_page >= 0 ? lightmap_irradiance(n) : v_irradiance + unlit_irradiance;
    f_radiance = vec4(v_albedo * UBER_INV_PI * E + v_emissive, 1.0);
}
