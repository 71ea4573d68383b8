// Test harness of decode.glsl: decode N records read from a float buffer.
//
// Variants (one #define each, written by uberbake.runtime.glsl):
//   UBER_TEST_AHD    record = A.rgb En.rgb d.xyz n_surface.xyz n_shading.xyz  (15 floats)
//   UBER_TEST_SH_L1  record = sh[0..3].rgb n.xyz                              (15 floats)
//   UBER_TEST_SH_L2  record = sh[0..8].rgb n.xyz                              (30 floats)
// Output: 3 floats (irradiance RGB) per record. Plain float arrays, so no
// std430 vec3 padding is involved. Used by tests/test_glsl_decode.py.
#include "decode.glsl"

layout(local_size_x = 64) in;

layout(std430, binding = 0) readonly buffer Inputs { float inputs[]; };
layout(std430, binding = 1) writeonly buffer Outputs { float outputs[]; };

uniform uint n_records;

vec3 rd3(uint base) { return vec3(inputs[base], inputs[base + 1u], inputs[base + 2u]); }

void main()
{
    uint i = gl_GlobalInvocationID.x;
    if (i >= n_records)
        return;
    vec3 e;
#if defined(UBER_TEST_AHD)
    uint b = i * 15u;
    e = uber_decode_ahd(rd3(b), rd3(b + 3u), rd3(b + 6u), rd3(b + 9u), rd3(b + 12u));
#elif defined(UBER_TEST_SH_L1)
    uint b = i * 15u;
    vec3 sh[4];
    for (uint c = 0u; c < 4u; ++c)
        sh[c] = rd3(b + 3u * c);
    e = uber_irradiance_sh_l1(sh, rd3(b + 12u));
#elif defined(UBER_TEST_SH_L2)
    uint b = i * 30u;
    vec3 sh[9];
    for (uint c = 0u; c < 9u; ++c)
        sh[c] = rd3(b + 3u * c);
    e = uber_irradiance_sh_l2(sh, rd3(b + 27u));
#else
#error "define one of UBER_TEST_AHD, UBER_TEST_SH_L1, UBER_TEST_SH_L2"
#endif
    outputs[3u * i] = e.x;
    outputs[3u * i + 1u] = e.y;
    outputs[3u * i + 2u] = e.z;
}
