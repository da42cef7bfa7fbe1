#version 300 es
// Mesh pass: world position, normal and texture coordinates for btf.frag.glsl.
// Probe pass (uProbe = 1 or 2): a full-screen quad whose uv spans [0, 1]^2 of the tile.
precision highp float;

layout(location = 0) in vec3 aPosition;
layout(location = 1) in vec3 aNormal;
layout(location = 2) in vec2 aUV;

uniform mat4 uViewProj;
uniform int uProbe;

out vec3 vWorld;
out vec3 vNormal;
out vec2 vUV;

void main() {
    if (uProbe >= 1) {
        vWorld = vec3(aPosition.xy, 0.0);
        vNormal = vec3(0.0, 0.0, 1.0);
        vUV = 0.5 * aPosition.xy + 0.5;
        gl_Position = vec4(aPosition.xy, 0.0, 1.0);
        return;
    }
    vWorld = aPosition;
    vNormal = aNormal;
    vUV = aUV;
    gl_Position = uViewProj * vec4(aPosition, 1.0);
}
