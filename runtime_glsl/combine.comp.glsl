// Recombination of dynamic light sets: out = base + sum over enabled sets of w_j * S_j.
// DESIGN.md section 6; host: uberbake/runtime/host.py; docs/runtime.md.
//
// Defines injected by the host (before a #line directive):
//   C_CHANNELS      float channels per receiver
//   LOCAL_SIZE      work-group size = maximum receivers per tile
//   CHANNEL_COLOUR  int[](...) of length C_CHANNELS: 0/1/2 = weighted by w.r/g/b,
//                   -1 = not combined (kept from the base)
//
// One dispatch per (value page, output page) pair touched by the update; work
// group g recombines tile work[work_offset + g]. Each output float is written
// exactly once, from registers; the output is never read.
#include "layout.glsl"

layout(local_size_x = LOCAL_SIZE) in;

layout(std430, binding = 0) readonly buffer Tiles { Tile tiles[]; };
layout(std430, binding = 1) readonly buffer Receivers { uint receivers[]; };
layout(std430, binding = 2) readonly buffer SetIndex { uint set_index[]; };
layout(std430, binding = 3) readonly buffer Weights { SetWeight weights[]; };
layout(std430, binding = 4) readonly buffer WorkList { uint work[]; };
layout(std430, binding = 5) readonly buffer Values { float values[]; };
layout(std430, binding = 6) readonly buffer Base { float base_values[]; };
layout(std430, binding = 7) writeonly buffer Output { float out_values[]; };

uniform uint work_offset;          // first work-list entry of this dispatch
uniform uint page_first_receiver;  // receiver index of the first receiver of the bound base/output page

const int channel_colour[C_CHANNELS] = CHANNEL_COLOUR;

void main() {
    Tile t = tiles[work[work_offset + gl_WorkGroupID.x]];
    uint i = gl_LocalInvocationID.x;
    if (i >= t.receiver_count) {
        return;
    }
    uint r = (receivers[t.receiver_offset + i] - page_first_receiver) * uint(C_CHANNELS);

    // precise: no fused multiply-add, so the result equals the float32 numpy reference
    precise float acc[C_CHANNELS];
    for (int c = 0; c < C_CHANNELS; ++c) {
        acc[c] = base_values[r + uint(c)];
    }
    uint stride = t.receiver_count * uint(C_CHANNELS);
    uint v = t.value_offset + i * uint(C_CHANNELS);
    for (uint s = 0u; s < t.set_count; ++s, v += stride) {
        vec3 w = weights[set_index[t.set_offset + s]].rgb;
        if (all(equal(w, vec3(0.0)))) {
            continue;  // disabled set: its values are not even read
        }
        for (int c = 0; c < C_CHANNELS; ++c) {
            int k = channel_colour[c];
            if (k >= 0) {
                precise float term = w[k] * values[v + uint(c)];
                acc[c] = acc[c] + term;
            }
        }
    }
    for (int c = 0; c < C_CHANNELS; ++c) {
        out_values[r + uint(c)] = acc[c];
    }
}
