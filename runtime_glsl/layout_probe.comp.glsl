// Test probe (tests/test_runtime.py): writes a known value into every member of
// every shared struct so the host can check the numpy dtypes' offsets and strides
// against the layout the driver actually uses.
#include "layout.glsl"

layout(local_size_x = 1) in;

layout(std430, binding = 0) writeonly buffer ProbeTiles { Tile probe_tiles[]; };
layout(std430, binding = 1) writeonly buffer ProbeWeights { SetWeight probe_weights[]; };

void main() {
    for (uint i = 0u; i < 3u; ++i) {
        uint b = 100u * (i + 1u);
        probe_tiles[i].receiver_offset = b + 1u;
        probe_tiles[i].receiver_count = b + 2u;
        probe_tiles[i].set_offset = b + 3u;
        probe_tiles[i].set_count = b + 4u;
        probe_tiles[i].value_offset = b + 5u;
        probe_tiles[i].value_page = b + 6u;
        probe_tiles[i].out_page = b + 7u;
        probe_tiles[i].combination = b + 8u;
        probe_weights[i].rgb = vec3(float(b) + 1.0, float(b) + 2.0, float(b) + 3.0);
        probe_weights[i].pad = float(b) + 4.0;
    }
}
