// Shared std430 structs of the UberBake runtime.
// Mirrored by numpy structured dtypes in uberbake/runtime/layout.py
// (TILE_DTYPE, SET_WEIGHT_DTYPE); tests/test_runtime.py checks they agree.

// A run of at most LOCAL_SIZE receivers of one combination, all in one output
// page; one work group recombines one tile.
struct Tile {
    uint receiver_offset; // first entry of the tile in Receivers.receivers[]
    uint receiver_count;  // receivers in the tile, 1..LOCAL_SIZE
    uint set_offset;      // first entry of the tile's combination in SetIndex.set_index[]
    uint set_count;       // sets of the combination (ascending ids)
    uint value_offset;    // first float of the tile's block in its value page
    uint value_page;      // value page holding the block (the host binds it)
    uint out_page;        // base/output page of the receivers (the host binds it)
    uint combination;     // combination id (diagnostics)
};

// Weight of one set; a set whose rgb is exactly (0, 0, 0) is disabled and skipped.
struct SetWeight {
    vec3 rgb;
    float pad;
};
