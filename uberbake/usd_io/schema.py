"""Names of the UberBake codeless schemas: types, API schemas, attributes, tokens.

This is the single place in Python that spells them; ``schemas/schema.usda`` is
the single source of the schema itself (and its docs). A test checks that every
name here exists in the registered schema with the documented fallback.
"""
from __future__ import annotations

NS = "uberbake:"

# Typed prims
LIGHT_SET = "UberLightSet"
DOOR = "UberDoor"
PROBE_VOLUME = "UberProbeVolume"
BAKE_SETTINGS = "UberBakeSettings"

# Single-apply API schemas
LIGHT_API = "UberLightAPI"          # on UsdLux lights and emissive gprims
LIGHTMAP_API = "UberLightmapAPI"    # on gprims (meshes)

# --- UberLightSet (prim carries the builtin CollectionAPI:lights) ---
LIGHT_SET_COLLECTION = "lights"            # collection:lights:includes / membershipExpression
LIGHT_SET_DYNAMIC = NS + "dynamic"         # bool, fallback True
LIGHT_SET_DEFAULT_WEIGHT = NS + "defaultWeight"   # color3f, fallback (1,1,1)
LIGHT_SET_THRESHOLD = NS + "receiverThreshold"    # float >= 0, fallback 0.001 (relative)
LIGHT_SET_MAX_DROPPED = NS + "maxDroppedEnergy"   # float in [0,1], fallback 0.01

# --- UberLightAPI ---
LIGHT_DIRECT = NS + "direct"               # token: baked | runtime, fallback baked
DIRECT_BAKED = "baked"
DIRECT_RUNTIME = "runtime"

# --- UberDoor (Xformable; opening bounds in the door prim's local space) ---
DOOR_LEAF = NS + "leaf"                    # relationship -> gprims / xforms of the leaf
DOOR_OPENING_MIN = NS + "openingMin"       # point3f
DOOR_OPENING_MAX = NS + "openingMax"       # point3f
DOOR_DEFAULT_OPENING = NS + "defaultOpening"   # float in [0,1], fallback 0
DOOR_THRESHOLD = NS + "receiverThreshold"      # float >= 0, fallback 0.001

# --- UberProbeVolume (Xformable; bounds in local space) ---
PROBE_KIND = NS + "kind"                   # token: local | global, fallback local
PROBE_LOCAL = "local"
PROBE_GLOBAL = "global"
PROBE_BOUNDS_MIN = NS + "boundsMin"        # point3f
PROBE_BOUNDS_MAX = NS + "boundsMax"        # point3f
PROBE_TARGETS = NS + "targets"             # relationship (local grid around these prims)
PROBE_SPACING = NS + "spacing"             # float > 0 (local grid), fallback 0.25
PROBE_RESOLUTION = NS + "resolution"       # int3, (0,0,0) = use spacing
PROBE_MIN_SPACING = NS + "minSpacing"      # float > 0 (global), fallback 0.5
PROBE_MAX_SPACING = NS + "maxSpacing"      # float >= minSpacing (global), fallback 4.0

# --- UberLightmapAPI ---
LM_RECEIVE = NS + "receive"                # token: lightmap | localGrid | globalGrid | none
RECEIVE_LIGHTMAP = "lightmap"
RECEIVE_LOCAL_GRID = "localGrid"
RECEIVE_GLOBAL_GRID = "globalGrid"
RECEIVE_NONE = "none"
RECEIVE_MODES = (RECEIVE_LIGHTMAP, RECEIVE_LOCAL_GRID, RECEIVE_GLOBAL_GRID, RECEIVE_NONE)
LM_TEXEL_DENSITY_SCALE = NS + "texelDensityScale"  # float > 0, fallback 1
LM_UV_PRIMVAR = NS + "lightmapUV"          # token, fallback "uberLightmapST"
LM_CASTS_SHADOWS = NS + "castsShadows"     # bool, fallback True
DEFAULT_LIGHTMAP_UV = "uberLightmapST"

# --- UberBakeSettings ---
SET_QUALITY = NS + "quality"               # token: draft | medium | high | ultra, fallback medium
SET_SAMPLES = NS + "samples"               # int >= 0, 0 = preset
SET_MAX_BOUNCES = NS + "maxBounces"        # int >= -1, -1 = preset
SET_SEED = NS + "seed"                     # int, fallback 0
SET_SH_ORDER = NS + "shOrder"              # int in {1, 2}, fallback 1
SET_TEXELS_PER_UNIT = NS + "texelsPerUnit" # float >= 0, 0 = preset (per metre, scaled by metersPerUnit)
SET_ENCODING = NS + "encoding"             # token: ahd | sh, fallback ahd
SET_OUTPUT_LAYER = NS + "outputLayer"      # asset, fallback @@ (CLI -o wins)
SET_IMAGE_DIR = NS + "imageDir"            # string, fallback "lightmaps"
