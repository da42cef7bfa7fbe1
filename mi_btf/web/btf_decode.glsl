// The packed-BTF decoder in GLSL ES 3.00, shared by the viewer (btf.frag.glsl) and the three.js
// material (BTFMaterial.js): what mi_btf/drdecode.py does, from the same tables.
//   1. parabolic-map grid cell -> start triangle, visibility walk of at most WALK_STEPS steps
//   2. Hatka-Haindl weights w_i ~ |d . n_i| (n_i: edge normal opposite vertex i), sum 1
//   3. light weights w_b cos(theta_l) / cos(theta_b): the apparent BRDF is blended (cosineWeights)
//   4. sum over the 3 x 3 (view, light) pairs of sum_k L_k(s(v), uv_v) R[k, v, l], with
//      uv_v = uv + h_q (t(q) - t(v)) for a file with a parallax height (docs/format.md 3.9), else uv
// L layers are filtered by the hardware (bilinear + mipmaps; PCA is linear, so filtering
// the layers filters the BTF), then dequantized: offset + scale * q.
// A uniform sky of unit radiance, skyBTF: per view and component the light integral of R
// (uSky, filled by btf_sky.frag.glsl), weighted like the view side of decodeBTF.
// Included by '#include "btf_decode.glsl"' (resolved by the JS loaders); needs precision highp.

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

uniform sampler2D uHeight;        // W x H: parallax height (tile widths), R32F; 1 x 1 without one
uniform sampler2D uViewT;         // width V: t(v) of each measured view (RG)
uniform int uParallax;            // 1: the file has a height

uniform int uComponents;          // components in use (layers 0..uComponents)
uniform int uSubsets;
uniform int uViews;
uniform sampler2D uSky;           // width V, height C+1: RGB light integral of R[k, v, .] (skyBTF)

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

// h(uv): the height map bilinear (texel centres at (i + 1/2) / W, wrapping), by hand (R32F
// need not be filterable)
float heightAt(vec2 uv) {
    ivec2 n = textureSize(uHeight, 0);
    vec2 x = uv * vec2(n) - 0.5, x0 = floor(x), f = x - x0;
    ivec2 i0 = ivec2(x0 - floor(x0 / vec2(n)) * vec2(n)), i1 = (i0 + 1) % n;
    return mix(mix(texelFetch(uHeight, i0, 0).r, texelFetch(uHeight, ivec2(i1.x, i0.y), 0).r, f.x),
               mix(texelFetch(uHeight, ivec2(i0.x, i1.y), 0).r, texelFetch(uHeight, i1, 0).r, f.x), f.y);
}

// t(d) = (d.x, d.y W / H) / max(d.z, Z_FLOOR), d on the upper hemisphere (docs/format.md 3.9)
#define Z_FLOOR 0.01
vec2 parallaxT(vec3 d) {
    d = toHemisphere(d);
    vec2 n = vec2(textureSize(uHeight, 0));
    return vec2(d.x, d.y * n.x / n.y) / max(d.z, Z_FLOOR);
}

// h_q: the height of the point a query at uv seen with parallax direction tq sees, after
// PARALLAX_STEPS fixed-point steps h <- h(uv + h tq) from h(uv) (docs/format.md 3.9)
#define PARALLAX_STEPS 2
float queryHeight(vec2 uv, vec2 tq) {
    if (uParallax != 1) return 0.0;
    float h = heightAt(uv);
    for (int i = 0; i < PARALLAX_STEPS; ++i) h = heightAt(uv + h * tq);
    return h;
}

// The uv view vertex v is fetched at, for a query at uv seen with parallax direction tq, height hq
vec2 vertexUV(vec2 uv, float hq, vec2 tq, int v) {
    return uParallax == 1 ? uv + hq * (tq - texelFetch(uViewT, ivec2(v, 0), 0).rg) : uv;
}

// L_k of subset s at uv, dequantized: offset + scale * q (the hardware filters q)
float layerValue(vec2 uv, vec2 gx, vec2 gy, int s, int k) {
    vec2 rg = texelFetch(uRange, ivec2(s, k), 0).xy;
    return rg.x + rg.y * textureGrad(uL, vec3(uv, float(k * uSubsets + s)), gx, gy).r;
}

// sum_b w_b R[k, v, l_b]: the light side of component k for view v
vec3 lightWeights(ivec3 li, vec3 w, int k, int v) {
    return w.x * texelFetch(uR, ivec2(li.x, k * uViews + v), 0).rgb
         + w.y * texelFetch(uR, ivec2(li.y, k * uViews + v), 0).rgb
         + w.z * texelFetch(uR, ivec2(li.z, k * uViews + v), 0).rgb;
}

vec3 decodeBTF(vec2 uv, vec2 gx, vec2 gy, vec3 wv, vec3 wl) {
    ivec3 vi, li;
    vec3 wvw, wlw;
    lookupDir(uVPlanes, uVIndex, uVAdj, uVGrid, wv, vi, wvw);
    lookupDir(uLPlanes, uLIndex, uLAdj, uLGrid, wl, li, wlw);
    wlw = cosineWeights(li, wlw, wl);
    vec2 tq = parallaxT(wv);
    float hq = queryHeight(uv, tq);
    vec3 acc = vec3(0.0);
    for (int a = 0; a < 3; ++a) {
        int v = vi[a];
        int s = texelFetch(uSubset, ivec2(v, 0), 0).r;
        vec2 uva = vertexUV(uv, hq, tq, v);
        for (int k = 0; k <= uComponents; ++k) {
            acc += wvw[a] * layerValue(uva, gx, gy, s, k) * lightWeights(li, wlw, k, v);
        }
    }
    return acc;
}

// Radiance under a uniform sky of unit radiance, seen from wv (texture frame)
vec3 skyBTF(vec2 uv, vec2 gx, vec2 gy, vec3 wv) {
    ivec3 vi;
    vec3 wvw;
    lookupDir(uVPlanes, uVIndex, uVAdj, uVGrid, wv, vi, wvw);
    vec2 tq = parallaxT(wv);
    float hq = queryHeight(uv, tq);
    vec3 acc = vec3(0.0);
    for (int a = 0; a < 3; ++a) {
        int v = vi[a];
        int s = texelFetch(uSubset, ivec2(v, 0), 0).r;
        vec2 uva = vertexUV(uv, hq, tq, v);
        for (int k = 0; k <= uComponents; ++k) {
            acc += wvw[a] * layerValue(uva, gx, gy, s, k) * texelFetch(uSky, ivec2(v, k), 0).rgb;
        }
    }
    return acc;
}
