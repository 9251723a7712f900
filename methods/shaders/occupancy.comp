// The ray marcher's occupancy grid (docs/design.md §9): per coarse cell of u_cell^3 voxels, the largest density
// any point of the cell can read. A trilinear fetch at a point whose texel coordinate lies in [c B, (c + 1) B)
// reads voxels floor(u - 1/2) and the next, so the cell's footprint is voxels c B - 1 .. (c + 1) B on each axis
// (clamped to the grid, as CLAMP_TO_EDGE clamps): where this maximum is 0, every sample in the cell is exactly 0.
layout(local_size_x = 4, local_size_y = 4, local_size_z = 4) in;
layout(r32f, binding = 0) uniform writeonly image3D u_occupancy_image;
uniform ivec3 u_occupancy_dims;
uniform int u_occupancy_voxels;  // voxels per side of a coarse cell

void main() {
    ivec3 c = ivec3(gl_GlobalInvocationID);
    if (any(greaterThanEqual(c, u_occupancy_dims))) return;
    ivec3 n = textureSize(u_volume, 0);
    ivec3 lo = max(c * u_occupancy_voxels - 1, ivec3(0));
    ivec3 hi = min((c + 1) * u_occupancy_voxels, n - 1);
    float peak = 0.0;
    for (int z = lo.z; z <= hi.z; ++z)
        for (int y = lo.y; y <= hi.y; ++y)
            for (int x = lo.x; x <= hi.x; ++x)
                peak = max(peak, texelFetch(u_volume, ivec3(x, y, z), 0).r);
    imageStore(u_occupancy_image, c, vec4(peak));
}
