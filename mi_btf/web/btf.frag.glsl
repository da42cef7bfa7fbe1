#version 300 es
// The viewer's fragment shader: the shared decoder (btf_decode.glsl) lit by one directional
// light, or probed at given texture-frame directions for the parity tests.
precision highp float;
precision highp int;
precision highp sampler2D;
precision highp sampler2DArray;
precision highp isampler2D;

#include "btf_decode.glsl"

uniform float uScale;
uniform vec2 uTiling;
uniform vec3 uEye;                // world camera position
uniform vec3 uLightDir;           // world direction towards the light
uniform float uIrradiance;
uniform float uExposure;          // stops, display pass only
uniform int uProbe;               // 1: constant texture-frame directions, 2: a pair per pixel; linear output
uniform sampler2D uProbeDirs;     // uProbe 2, width w, height 2h: view of pixel (x, y) at (x, y), light at (x, y + h)
uniform vec3 uProbeView;
uniform vec3 uProbeLight;
uniform int uLinear;              // 1: write linear values (float target)

in vec3 vWorld;
in vec3 vNormal;
in vec2 vUV;
out vec4 fragColor;

vec3 srgb(vec3 x) {
    x = clamp(x, 0.0, 1.0);
    return mix(12.92 * x, 1.055 * pow(x, vec3(1.0 / 2.4)) - 0.055, step(0.0031308, x));
}

void main() {
    vec3 value;
    vec2 uv = vUV * uTiling;
    if (uProbe >= 1) {                              // level 0, exactly bilinear
        vec3 pv = uProbeView, pl = uProbeLight;
        if (uProbe == 2) {
            ivec2 px = ivec2(gl_FragCoord.xy);
            pv = texelFetch(uProbeDirs, px, 0).xyz;
            pl = texelFetch(uProbeDirs, px + ivec2(0, textureSize(uProbeDirs, 0).y / 2), 0).xyz;
        }
        value = decodeBTF(uv, vec2(0.0), vec2(0.0), pv, pl) * uScale;
        value = (pv.z > 0.0 && pl.z > 0.0) ? value : vec3(0.0);
    } else {
        vec2 gx = dFdx(uv), gy = dFdy(uv);          // uniform control flow: explicit gradients
        // texture frame from screen-space derivatives: x along dp/du, z the normal
        vec3 n = normalize(vNormal);
        vec3 dp1 = dFdx(vWorld), dp2 = dFdy(vWorld);
        vec2 du1 = dFdx(vUV), du2 = dFdy(vUV);
        vec3 t = dp1 * du2.y - dp2 * du1.y;
        t = normalize(t - n * dot(n, t));
        vec3 b = cross(n, t);
        vec3 toEye = normalize(uEye - vWorld);
        if (dot(toEye, n) < 0.0) n = -n;            // seen from behind: the other side
        vec3 wv = vec3(dot(toEye, t), dot(toEye, b), dot(toEye, n));
        vec3 wl = vec3(dot(uLightDir, t), dot(uLightDir, b), dot(uLightDir, n));
        value = max(decodeBTF(uv, gx, gy, wv, wl), 0.0) * uScale * uIrradiance;
        value = (wv.z > 0.0 && wl.z > 0.0) ? value : vec3(0.0);
    }
    fragColor = uLinear == 1 ? vec4(value, 1.0) : vec4(srgb(value * exp2(uExposure)), 1.0);
}
