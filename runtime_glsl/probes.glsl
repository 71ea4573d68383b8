// Probe-grid evaluators: local light grids (LLG) and the global tet grid (GLG).
//
// GLSL twins of the Python references, tested against them on the same data
// (tests/test_probes_glsl.py):
//   uber_llg_covers / uber_llg_irradiance  <-> uberbake.probes.query.local_weights /
//                                              evaluate_local (LocalGrid 'gradient' mode)
//   uber_glg_irradiance                    <-> GlobalGrid.evaluate(use_visibility=True)
// Probes hold L1 RADIANCE SH, coefficient order [Y00, Y1-1 (y), Y10 (z), Y11 (x)],
// RGB; irradiance uses uber_irradiance_sh_l1 of decode.glsl.
//
// Buffers (std430; numpy twins in uberbake.probes.query: LLG_HEADER_DTYPE,
// LLG_PROBE_DTYPE, GLG_TET_DTYPE, GLG_PROBE_DTYPE, GLG_META_DTYPE, filled by
// pack_local_grids / pack_global_grid). Binding points can be moved by defining
// UBER_LLG_BINDING, UBER_LLG_BINDING_1, UBER_LLG_BINDING_2 (headers, index, probes)
// and UBER_GLG_BINDING, _1, _2 (meta, tets, probes) before the include (all three). Define UBER_NO_LLG or
// UBER_NO_GLG to leave one family out.
#ifndef UBER_PROBES_GLSL
#define UBER_PROBES_GLSL

#include "decode.glsl"

// GLSL 4.30 needs literal binding numbers: one define per buffer.
#ifndef UBER_LLG_BINDING
#define UBER_LLG_BINDING 4
#define UBER_LLG_BINDING_1 5
#define UBER_LLG_BINDING_2 6
#endif
#ifndef UBER_GLG_BINDING
#define UBER_GLG_BINDING 7
#define UBER_GLG_BINDING_1 8
#define UBER_GLG_BINDING_2 9
#endif
#ifndef UBER_GLG_MAX_STEPS
#define UBER_GLG_MAX_STEPS 256
#endif

// Side rule of on-surface LLG queries: must equal uberbake.probes.query.SIDE_EPS.
const float UBER_LLG_SIDE_EPS = 1e-3;

#ifndef UBER_NO_LLG
struct UberLLGHeader {
    vec4 origin;     // xyz: lattice site (0,0,0); w: smallest spacing
    vec4 spacing;    // xyz: site spacing
    ivec4 dims;      // xyz: sites per axis; w: offset of this grid in uber_llg_index
    ivec4 info;      // x: offset of its probes in uber_llg_probes; y: probe count
};
struct UberLLGProbe {
    vec4 position;   // xyz (moved out of geometry where needed)
    float sh[12];    // [3 c + ch]
    float grad[36];  // [9 c + 3 ch + axis]
};
layout(std430, binding = UBER_LLG_BINDING) readonly buffer UberLLGHeaders { UberLLGHeader uber_llg_headers[]; };
layout(std430, binding = UBER_LLG_BINDING_1) readonly buffer UberLLGIndex { int uber_llg_index[]; };
layout(std430, binding = UBER_LLG_BINDING_2) readonly buffer UberLLGProbes { UberLLGProbe uber_llg_probes[]; };

// Corner probes and renormalised weights of the cell around p (Python local_weights).
// Returns false where no corner probe exists (then w == 0).
bool uber_llg_corners(uint g, vec3 p, vec3 n, bool on_surface, out int idx[8], out float w[8], out ivec3 base)
{
    UberLLGHeader h = uber_llg_headers[g];
    vec3 rel = (p - h.origin.xyz) / h.spacing.xyz;
    base = clamp(ivec3(floor(rel)), ivec3(0), h.dims.xyz - 2);
    vec3 t = clamp(rel - vec3(base), 0.0, 1.0);
    float s = 0.0, sf = 0.0;
    float wf[8];
    for (int c = 0; c < 8; ++c) {
        ivec3 o = ivec3((c >> 2) & 1, (c >> 1) & 1, c & 1);
        ivec3 site = base + o;
        int k = uber_llg_index[h.dims.w + (site.x * h.dims.y + site.y) * h.dims.z + site.z];
        vec3 f = mix(1.0 - t, t, vec3(o));
        float wc = k >= 0 ? f.x * f.y * f.z : 0.0;
        idx[c] = k;
        w[c] = wc;
        float front = 1.0;
        if (on_surface && k >= 0) {
            vec3 xc = uber_llg_probes[h.info.x + k].position.xyz;
            front = dot(xc - p, n) >= -UBER_LLG_SIDE_EPS * h.origin.w ? 1.0 : 0.0;
        }
        wf[c] = wc * front;
        s += wc;
        sf += wf[c];
    }
    if (on_surface && sf > 1e-12) {
        for (int c = 0; c < 8; ++c)
            w[c] = wf[c];
        s = sf;
    }
    bool ok = s > 1e-12;
    float inv = ok ? 1.0 / s : 0.0;
    for (int c = 0; c < 8; ++c)
        w[c] *= inv;
    return ok;
}

// Inside grid g's box and at least one corner probe present (LocalGrid.covers).
bool uber_llg_covers(uint g, vec3 p)
{
    UberLLGHeader h = uber_llg_headers[g];
    vec3 hi = h.origin.xyz + vec3(h.dims.xyz - 1) * h.spacing.xyz;
    if (any(lessThan(p, h.origin.xyz)) || any(greaterThan(p, hi)))
        return false;
    int idx[8];
    float w[8];
    ivec3 base;
    return uber_llg_corners(g, p, vec3(0.0), false, idx, w, base);
}

// Radiance SH at p by the gradient reconstruction
//   L = sum_c w_c [ L_c + g_c . (p - x_c - 1/2 (x_hat - y_c)) ],  x_hat = sum_c w_c y_c.
void uber_llg_sh(uint g, vec3 p, vec3 n, bool on_surface, out vec3 sh[4])
{
    int idx[8];
    float w[8];
    ivec3 base;
    for (int c = 0; c < 4; ++c)
        sh[c] = vec3(0.0);
    if (!uber_llg_corners(g, p, n, on_surface, idx, w, base))
        return;
    UberLLGHeader h = uber_llg_headers[g];
    vec3 xhat = vec3(0.0);
    for (int c = 0; c < 8; ++c) {
        vec3 y = h.origin.xyz + vec3(base + ivec3((c >> 2) & 1, (c >> 1) & 1, c & 1)) * h.spacing.xyz;
        xhat += w[c] * y;
    }
    for (int c = 0; c < 8; ++c) {
        if (w[c] == 0.0)
            continue;
        UberLLGProbe pr = uber_llg_probes[h.info.x + idx[c]];
        vec3 y = h.origin.xyz + vec3(base + ivec3((c >> 2) & 1, (c >> 1) & 1, c & 1)) * h.spacing.xyz;
        vec3 d = p - pr.position.xyz - 0.5 * (xhat - y);
        for (int j = 0; j < 4; ++j) {
            vec3 v;
            for (int ch = 0; ch < 3; ++ch) {
                int q = 9 * j + 3 * ch;
                v[ch] = pr.sh[3 * j + ch] + pr.grad[q] * d.x + pr.grad[q + 1] * d.y + pr.grad[q + 2] * d.z;
            }
            sh[j] += w[c] * v;
        }
    }
}

// Irradiance (>= 0) at p for normal n from local grid g. on_surface: p lies on a
// surface facing n; corner probes behind it are dropped (query.py's side rule).
vec3 uber_llg_irradiance(uint g, vec3 p, vec3 n, bool on_surface)
{
    vec3 nn = uber_normalize_or(n, vec3(0.0));
    vec3 sh[4];
    uber_llg_sh(g, p, nn, on_surface, sh);
    return uber_irradiance_sh_l1(sh, nn);
}
#endif // UBER_NO_LLG

#ifndef UBER_NO_GLG
struct UberTet {
    ivec4 v;         // probe indices
    ivec4 nb;        // tet across the face opposite v[i], -1 boundary
    uvec4 vis_lo;    // face_visibility bits 0..31 of vertex i
    uvec4 vis_hi;    // bits 32..63
};
struct UberGLGProbe {
    vec4 position;
    float sh[12];    // [3 c + ch]
};
layout(std430, binding = UBER_GLG_BINDING) readonly buffer UberGLGMeta {
    uint uber_glg_n_tets;
    uint uber_glg_n_samples;
    uint uber_glg_pad0;
    uint uber_glg_pad1;
    vec4 uber_glg_bary[64];
};
layout(std430, binding = UBER_GLG_BINDING_1) readonly buffer UberGLGTets { UberTet uber_glg_tets[]; };
layout(std430, binding = UBER_GLG_BINDING_2) readonly buffer UberGLGProbes { UberGLGProbe uber_glg_probes[]; };

// Barycentrics (l0, l1, l2, l3) of p in tet t: (l0,l1,l2) = T^-1 (p - v3), T = [v0-v3, v1-v3, v2-v3].
vec4 uber_tet_bary(int t, vec3 p)
{
    ivec4 v = uber_glg_tets[t].v;
    vec3 p3 = uber_glg_probes[v.w].position.xyz;
    vec3 a = uber_glg_probes[v.x].position.xyz - p3;
    vec3 b = uber_glg_probes[v.y].position.xyz - p3;
    vec3 c = uber_glg_probes[v.z].position.xyz - p3;
    float det = dot(a, cross(b, c));
    float L = max(max(length(a), length(b)), length(c));
    if (abs(det) <= 1e-6 * L * L * L)
        return vec4(-1.0, -1.0, -1.0, 4.0);      // near-flat: never "inside", walk on
    vec3 q = p - p3;
    vec3 l = vec3(dot(cross(b, c), q), dot(cross(c, a), q), dot(cross(a, b), q)) / det;
    return vec4(l, 1.0 - l.x - l.y - l.z);
}

// Locate p by a bounded walk from tet `tet` (updated: start the next query there),
// then drop the probes whose face-visibility bit for the nearest sample is clear
// and renormalise (GlobalGrid.weights). Returns the weights; inside = the walk
// ended in a tet containing p (else the weights of the last tet, clamped >= 0).
vec4 uber_glg_weights(vec3 p, vec3 n, bool on_surface, bool use_visibility, inout int tet,
                      out bool inside, out int sample_k, out int steps)
{
    inside = false;
    sample_k = -1;
    int t = clamp(tet, 0, int(uber_glg_n_tets) - 1);
    vec4 l = vec4(0.25);
    for (steps = 0; steps < UBER_GLG_MAX_STEPS; ++steps) {
        l = uber_tet_bary(t, p);
        int j = 0;
        float m = l.x;
        if (l.y < m) { m = l.y; j = 1; }
        if (l.z < m) { m = l.z; j = 2; }
        if (l.w < m) { m = l.w; j = 3; }
        if (m >= -1e-6) { inside = true; break; }
        int nx = uber_glg_tets[t].nb[j];
        if (nx < 0)
            break;
        t = nx;
    }
    tet = t;
    vec4 w = max(l, vec4(0.0));
    float s = w.x + w.y + w.z + w.w;
    w = s > 1e-12 ? w / s : vec4(0.25);
    if (!use_visibility || uber_glg_n_samples == 0u)
        return w;
    ivec4 v = uber_glg_tets[t].v;
    vec3 c0 = uber_glg_probes[v.x].position.xyz, c1 = uber_glg_probes[v.y].position.xyz;
    vec3 c2 = uber_glg_probes[v.z].position.xyz, c3 = uber_glg_probes[v.w].position.xyz;
    float best = 3.4e38, best_front = 3.4e38;
    int k_all = 0, k_front = -1;
    for (int k = 0; k < int(uber_glg_n_samples); ++k) {
        vec4 b = uber_glg_bary[k];
        vec3 smp = b.x * c0 + b.y * c1 + b.z * c2 + b.w * c3;
        vec3 d = smp - p;
        float d2 = dot(d, d);
        if (d2 < best) { best = d2; k_all = k; }
        if (on_surface && dot(d, n) >= 0.0 && d2 < best_front) { best_front = d2; k_front = k; }
    }
    int k = (on_surface && k_front >= 0) ? k_front : k_all;
    sample_k = k;
    uvec4 bits = k < 32 ? (uber_glg_tets[t].vis_lo >> uint(k)) & 1u
                        : (uber_glg_tets[t].vis_hi >> uint(k - 32)) & 1u;
    vec4 wv = w * vec4(bits);
    float sv = wv.x + wv.y + wv.z + wv.w;
    return sv > 1e-12 ? wv / sv : w;
}

// Irradiance (>= 0) at p for normal n from the global grid. on_surface: pick the
// visibility sample in front of n (receivers on static surfaces); false for
// points in the air. `tet` is the walk's start and receives the tet found.
vec3 uber_glg_irradiance(vec3 p, vec3 n, bool on_surface, inout int tet)
{
    if (uber_glg_n_tets == 0u)
        return vec3(0.0);
    vec3 nn = uber_normalize_or(n, vec3(0.0));
    bool inside;
    int k, steps;
    vec4 w = uber_glg_weights(p, nn, on_surface, true, tet, inside, k, steps);
    ivec4 v = uber_glg_tets[tet].v;
    vec3 sh[4];
    for (int j = 0; j < 4; ++j) {
        sh[j] = vec3(0.0);
        for (int i = 0; i < 4; ++i) {
            int pi = v[i];
            sh[j] += w[i] * vec3(uber_glg_probes[pi].sh[3 * j], uber_glg_probes[pi].sh[3 * j + 1],
                                 uber_glg_probes[pi].sh[3 * j + 2]);
        }
    }
    return uber_irradiance_sh_l1(sh, nn);
}
#endif // UBER_NO_GLG

#endif // UBER_PROBES_GLSL
