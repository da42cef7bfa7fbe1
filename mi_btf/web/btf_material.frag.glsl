// BTFMaterial's fragment shader: the shared decoder (btf_decode.glsl) lit by the scene's
// directional lights (three's directionalLights: view-space direction, colour = irradiance at
// normal incidence) and its ambient light (a uniform sky of radiance ambientLightColor / pi,
// exact from the BTF: skyBTF). The texture frame: x along increasing u, y along increasing v,
// z the shading normal; from the geometry's tangents (BTF_TANGENTS) or from screen derivatives.
#include <common>
#include <lights_pars_begin>

#include "btf_decode.glsl"

uniform float uScale;
uniform vec2 uTiling;
uniform int uProbe;               // 2: one (view, light) pair per pixel from uProbeDirs, linear output
uniform sampler2D uProbeDirs;     // width w, height 2h: view of pixel (x, y) at (x, y), light at (x, y + h)

in vec3 vViewPosition;
in vec3 vViewNormal;
in vec2 vUV;
#ifdef BTF_TANGENTS
in vec4 vViewTangent;
#endif
layout(location = 0) out highp vec4 pc_fragColor;
#define gl_FragColor pc_fragColor

void main() {
    vec2 uv = vUV * uTiling;
    if (uProbe >= 1) {                              // level 0, exactly bilinear
        ivec2 px = ivec2(gl_FragCoord.xy);
        vec3 pv = texelFetch(uProbeDirs, px, 0).xyz;
        vec3 pl = texelFetch(uProbeDirs, px + ivec2(0, textureSize(uProbeDirs, 0).y / 2), 0).xyz;
        vec3 value = decodeBTF(uv, vec2(0.0), vec2(0.0), pv, pl) * uScale;
        gl_FragColor = vec4((pv.z > 0.0 && pl.z > 0.0) ? value : vec3(0.0), 1.0);
        return;
    }
    vec2 gx = dFdx(uv), gy = dFdy(uv);              // uniform control flow: explicit gradients
    vec3 n = normalize(vViewNormal) * (gl_FrontFacing ? 1.0 : -1.0);
    vec3 dp1 = dFdx(vViewPosition), dp2 = dFdy(vViewPosition);
    vec2 du1 = dFdx(vUV), du2 = dFdy(vUV);
#ifdef BTF_TANGENTS
    vec3 t = vViewTangent.xyz;
    float hand = vViewTangent.w;
#else
    vec3 t = dp1 * du2.y - dp2 * du1.y;             // along increasing u
    float det = du1.x * du2.y - du1.y * du2.x;
    float hand = (dot(cross(dp1, dp2), n) * det < 0.0) ? -1.0 : 1.0;   // mirrored uv: y still along v
#endif
    t = normalize(t - n * dot(n, t));
    vec3 b = cross(n, t) * hand;
    vec3 toEye = isOrthographic ? vec3(0.0, 0.0, 1.0) : normalize(-vViewPosition);   // three's own rule
    vec3 wv = vec3(dot(toEye, t), dot(toEye, b), dot(toEye, n));
    vec3 radiance = vec3(0.0);
    if (wv.z > 0.0) {
#if NUM_DIR_LIGHTS > 0
        for (int i = 0; i < NUM_DIR_LIGHTS; ++i) {
            vec3 d = directionalLights[i].direction;
            vec3 wl = vec3(dot(d, t), dot(d, b), dot(d, n));
            if (wl.z > 0.0) radiance += max(decodeBTF(uv, gx, gy, wv, wl), 0.0) * directionalLights[i].color;
        }
#endif
        radiance += max(skyBTF(uv, gx, gy, wv), 0.0) * ambientLightColor * RECIPROCAL_PI;
    }
    gl_FragColor = vec4(radiance * uScale, 1.0);
    #include <tonemapping_fragment>
    #include <colorspace_fragment>
}
