// The uniform-sky table of a BTF: texel (v, k) = sum over a SKY_N x SKY_N equal-area grid of
// light directions w_j (solid angle 2 pi / SKY_N^2 each) of the interpolated R[k, v, .] at w_j,
// with the decoder's own light weights (lookupDir, cosineWeights): the light integral of the
// k-th component's weights under unit radiance, so skyBTF = sum_a w_a sum_k L_k S[k, v_a].
#include <common>

#include "btf_decode.glsl"

#define SKY_N 24

layout(location = 0) out highp vec4 pc_fragColor;

// Shirley-Chiu concentric map of [0, 1]^2 to the unit disk, lifted to the hemisphere with equal areas
vec3 squareToHemisphere(vec2 s) {
    vec2 p = 2.0 * s - 1.0;
    float r, phi;
    if (abs(p.x) > abs(p.y)) { r = p.x; phi = 0.25 * PI * p.y / p.x; }
    else if (p.y != 0.0) { r = p.y; phi = 0.5 * PI - 0.25 * PI * p.x / p.y; }
    else { r = 0.0; phi = 0.0; }
    vec2 d = r * vec2(cos(phi), sin(phi));
    float r2 = dot(d, d);
    return vec3(d * sqrt(max(2.0 - r2, 0.0)), 1.0 - r2);
}

void main() {
    ivec2 px = ivec2(gl_FragCoord.xy);
    int v = px.x, k = px.y;
    vec3 acc = vec3(0.0);
    for (int i = 0; i < SKY_N; ++i) {
        for (int j = 0; j < SKY_N; ++j) {
            vec3 wl = squareToHemisphere((vec2(i, j) + 0.5) / float(SKY_N));
            ivec3 li;
            vec3 w;
            lookupDir(uLPlanes, uLIndex, uLAdj, uLGrid, wl, li, w);
            acc += lightWeights(li, cosineWeights(li, w, wl), k, v);
        }
    }
    pc_fragColor = vec4(acc * (2.0 * PI / float(SKY_N * SKY_N)), 1.0);
}
