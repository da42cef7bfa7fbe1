#version 300 es
// The packed-BTF decoder in GLSL ES 3.00: what mi_btf/drdecode.py does, from the same tables.
//   1. parabolic-map grid cell -> start triangle, visibility walk of at most WALK_STEPS steps
//   2. Hatka-Haindl weights w_i ~ |d . n_i| (n_i: edge normal opposite vertex i), sum 1
//   3. light weights w_b cos(theta_l) / cos(theta_b): the apparent BRDF is blended (cosineWeights)
//   4. sum over the 3 x 3 (view, light) pairs of sum_k L_k(s(v), uv) R[k, v, l]
// L layers are filtered by the hardware (bilinear + mipmaps; PCA is linear, so filtering
// the layers filters the BTF), then dequantized: offset + scale * q.
precision highp float;
precision highp int;
precision highp sampler2D;
precision highp sampler2DArray;
precision highp isampler2D;

#define WALK_STEPS 8

uniform sampler2DArray uL;        // (C+1)·S layers, layer k·S + s, R8 / R32F, value q / qmax
uniform sampler2D uRange;         // width S, height C+1: (offset, scale)
uniform sampler2D uR;             // width Lt, height (C+1)·V: RGB weights, row k·V + v
uniform isampler2D uSubset;       // width V
uniform sampler2D uVPlanes;       // width 3, height T: edge normals
uniform isampler2D uVIndex;       // width 1, height T: measured indices
uniform isampler2D uVAdj;         // width 1, height T: neighbours (-1: none)
uniform isampler2D uVGrid;        // G x G start triangles
uniform sampler2D uLPlanes;
uniform isampler2D uLIndex;
uniform isampler2D uLAdj;
uniform isampler2D uLGrid;
uniform sampler2D uLRcpZ;         // width Lt: 1 / cos(theta) of each measured light direction

uniform int uComponents;          // components in use (layers 0..uComponents)
uniform int uSubsets;
uniform int uViews;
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

vec3 toHemisphere(vec3 d) {
    d.z = max(d.z, 0.0);
    float n = length(d);
    return n > 1e-12 ? d / n : vec3(0.0, 0.0, 1.0);
}

void lookupDir(sampler2D planes, isampler2D index, isampler2D adj, isampler2D grid, vec3 d,
               out ivec3 idx, out vec3 w) {
    d = toHemisphere(d);
    int g = textureSize(grid, 0).x;
    vec2 p = 0.5 + 0.5 * d.xy / (1.0 + d.z);
    ivec2 cell = clamp(ivec2(floor(p * float(g))), ivec2(0), ivec2(g - 1));
    int t = texelFetch(grid, cell, 0).r;
    vec3 s;
    for (int i = 0; i < WALK_STEPS; ++i) {
        s = vec3(dot(texelFetch(planes, ivec2(0, t), 0).xyz, d),
                 dot(texelFetch(planes, ivec2(1, t), 0).xyz, d),
                 dot(texelFetch(planes, ivec2(2, t), 0).xyz, d));
        int worst = (s.x <= s.y && s.x <= s.z) ? 0 : (s.y <= s.z ? 1 : 2);
        int next = texelFetch(adj, ivec2(0, t), 0)[worst];
        if (min(s.x, min(s.y, s.z)) >= 0.0 || next < 0) break;
        t = next;
    }
    s = abs(vec3(dot(texelFetch(planes, ivec2(0, t), 0).xyz, d),
                 dot(texelFetch(planes, ivec2(1, t), 0).xyz, d),
                 dot(texelFetch(planes, ivec2(2, t), 0).xyz, d)));
    w = s / max(s.x + s.y + s.z, 1e-30);
    idx = texelFetch(index, ivec2(0, t), 0).xyz;
}

// w'_b = w_b cos(theta_d) / cos(theta_b): blend value / cos(theta_light), restore the query's cosine
vec3 cosineWeights(ivec3 idx, vec3 w, vec3 d) {
    return w * toHemisphere(d).z * vec3(texelFetch(uLRcpZ, ivec2(idx.x, 0), 0).r,
                                        texelFetch(uLRcpZ, ivec2(idx.y, 0), 0).r,
                                        texelFetch(uLRcpZ, ivec2(idx.z, 0), 0).r);
}

vec3 decodeBTF(vec2 uv, vec2 gx, vec2 gy, vec3 wv, vec3 wl) {
    ivec3 vi, li;
    vec3 wvw, wlw;
    lookupDir(uVPlanes, uVIndex, uVAdj, uVGrid, wv, vi, wvw);
    lookupDir(uLPlanes, uLIndex, uLAdj, uLGrid, wl, li, wlw);
    wlw = cosineWeights(li, wlw, wl);
    vec3 acc = vec3(0.0);
    for (int a = 0; a < 3; ++a) {
        int v = vi[a];
        int s = texelFetch(uSubset, ivec2(v, 0), 0).r;
        for (int k = 0; k <= uComponents; ++k) {
            vec2 rg = texelFetch(uRange, ivec2(s, k), 0).xy;
            float lk = rg.x + rg.y * textureGrad(uL, vec3(uv, float(k * uSubsets + s)), gx, gy).r;
            vec3 r = wlw.x * texelFetch(uR, ivec2(li.x, k * uViews + v), 0).rgb
                   + wlw.y * texelFetch(uR, ivec2(li.y, k * uViews + v), 0).rgb
                   + wlw.z * texelFetch(uR, ivec2(li.z, k * uViews + v), 0).rgb;
            acc += wvw[a] * lk * r;
        }
    }
    return acc;
}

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
