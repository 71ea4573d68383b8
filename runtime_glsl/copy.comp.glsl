// Static pass: copy a base page into its output page, one receiver (C_CHANNELS
// floats) per invocation like combine.comp.glsl. Receivers in no combination
// get their value this way once, at start-up; it is also the benchmark's
// "static path" reference. Grid-stride loop so any page fits the work-group
// count limit.
// Defines injected by the host: C_CHANNELS, LOCAL_SIZE.
layout(local_size_x = LOCAL_SIZE) in;

layout(std430, binding = 6) readonly buffer Base { float base_values[]; };
layout(std430, binding = 7) writeonly buffer Output { float out_values[]; };

uniform uint n_receivers;  // receivers in the bound page

void main() {
    uint stride = gl_NumWorkGroups.x * uint(LOCAL_SIZE);
    for (uint r = gl_GlobalInvocationID.x; r < n_receivers; r += stride) {
        uint o = r * uint(C_CHANNELS);
        for (int c = 0; c < C_CHANNELS; ++c) {
            out_values[o + uint(c)] = base_values[o + uint(c)];
        }
    }
}
