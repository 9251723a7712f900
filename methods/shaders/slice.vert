// Slice polygons in world space, projected by either the camera or the light.
in vec3 in_position;
uniform mat4 u_clip_from_world;
out vec3 v_world;

void main() {
    v_world = in_position;
    gl_Position = u_clip_from_world * vec4(in_position, 1.0);
}
