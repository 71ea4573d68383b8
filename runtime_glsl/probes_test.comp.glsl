// Test harness of probes.glsl: evaluate N query records (tests/test_probes_glsl.py).
//
// Variants (one #define each):
//   UBER_TEST_LLG  record = p.xyz, grid, n.xyz, on_surface          -> E.rgb, covers, 0, 0, 0, 0
//   UBER_TEST_GLG  record = p.xyz, start tet, n.xyz, on_surface     -> E.rgb, tet, sample k, steps, inside, 0
// Records are 8 floats in, 8 floats out (plain float arrays: no vec3 padding).
#if defined(UBER_TEST_LLG)
#define UBER_NO_GLG
#elif defined(UBER_TEST_GLG)
#define UBER_NO_LLG
#else
#error "define UBER_TEST_LLG or UBER_TEST_GLG"
#endif
#define UBER_LLG_BINDING 2
#define UBER_LLG_BINDING_1 3
#define UBER_LLG_BINDING_2 4
#define UBER_GLG_BINDING 2
#define UBER_GLG_BINDING_1 3
#define UBER_GLG_BINDING_2 4
#include "probes.glsl"

layout(local_size_x = 64) in;

layout(std430, binding = 0) readonly buffer Inputs { float inputs[]; };
layout(std430, binding = 1) writeonly buffer Outputs { float outputs[]; };

uniform uint n_records;

void main()
{
    uint i = gl_GlobalInvocationID.x;
    if (i >= n_records)
        return;
    uint b = 8u * i;
    vec3 p = vec3(inputs[b], inputs[b + 1u], inputs[b + 2u]);
    vec3 n = vec3(inputs[b + 4u], inputs[b + 5u], inputs[b + 6u]);
    bool on_surface = inputs[b + 7u] != 0.0;
    float aux[5] = float[5](0.0, 0.0, 0.0, 0.0, 0.0);
    vec3 e;
#if defined(UBER_TEST_LLG)
    uint g = uint(inputs[b + 3u]);
    bool cov = uber_llg_covers(g, p);
    e = cov ? uber_llg_irradiance(g, p, n, on_surface) : vec3(0.0);
    aux[0] = cov ? 1.0 : 0.0;
#else
    int tet = int(inputs[b + 3u]);
    vec3 nn = uber_normalize_or(n, vec3(0.0));
    bool inside;
    int k, steps;
    int t0 = tet;
    uber_glg_weights(p, nn, on_surface, true, t0, inside, k, steps);
    e = uber_glg_irradiance(p, n, on_surface, tet);
    aux[0] = float(tet);
    aux[1] = float(k);
    aux[2] = float(steps);
    aux[3] = inside ? 1.0 : 0.0;
#endif
    outputs[b] = e.x;
    outputs[b + 1u] = e.y;
    outputs[b + 2u] = e.z;
    for (uint j = 0u; j < 5u; ++j)
        outputs[b + 3u + j] = aux[j];
}
