// Preview renderer, vertex stage: flat world-space triangles with per-corner
// world normal, lightmap atlas UV (pixel coordinates / padded page size),
// page index, constant material colours and, for triangles without a page,
// the probes' irradiance at the corner. uberbake/runtime/preview.py.

uniform mat4 clip_from_world;

in vec3 in_position;    // world space
in vec3 in_normal;      // world space shading normal (unperturbed)
in vec2 in_uv;          // atlas texture coordinate, t = pixel row / height (row 0 = top)
in int in_page;         // lightmap page, -1 = not lightmapped
in vec3 in_albedo;      // linear diffuse albedo
in vec3 in_emissive;    // emitted radiance
in vec3 in_irradiance;  // probe irradiance at the corner (triangles without a page; else 0)

out vec3 v_normal;
out vec2 v_uv;
flat out int v_page;
flat out vec3 v_albedo;
flat out vec3 v_emissive;
out vec3 v_irradiance;

void main()
{
    v_normal = in_normal;
    v_uv = in_uv;
    v_page = in_page;
    v_albedo = in_albedo;
    v_emissive = in_emissive;
    v_irradiance = in_irradiance;
    gl_Position = clip_from_world * vec4(in_position, 1.0);
}
