// Copies the slice polygon of the spread light buffer back into the light buffer (light_spread.frag).
uniform sampler2D u_light_after;
out vec4 out_light;

void main() {
    out_light = TEXEL2D(u_light_after, ivec2(gl_FragCoord.xy));
}
