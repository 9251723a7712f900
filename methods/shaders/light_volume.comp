// The ray marcher's light-transmittance volume (docs/design.md §9), one dispatch per layer: each texel
// marches toward the sun from its centre (the same secondary march as shadow=march), so the volume's only
// error beyond the march is its trilinear reconstruction between texel centres.
layout(local_size_x = 8, local_size_y = 8, local_size_z = 1) in;
layout(IMAGE_FORMAT, binding = 0) uniform writeonly image3D u_light_image;
uniform ivec3 u_light_dims;
uniform int u_layer;  // the z layer this dispatch writes
uniform vec3 u_cell;  // world size of one light texel
uniform int u_light_steps;
uniform float u_min_transmittance;

void main() {
    ivec3 idx = ivec3(gl_GlobalInvocationID.xy, u_layer);
    if (idx.x >= u_light_dims.x || idx.y >= u_light_dims.y) return;
    vec3 x = u_box_min + (vec3(idx) + 0.5) * u_cell;
    imageStore(u_light_image, idx, sun_march(x, u_light_steps, u_min_transmittance));
}
