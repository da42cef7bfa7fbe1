// BTFMaterial's vertex shader (a three.js ShaderMaterial, GLSL3: three declares position, normal,
// uv and the matrices). Probe pass (uProbe >= 1): a full-screen quad whose uv spans [0, 1]^2.
uniform int uProbe;

out vec3 vViewPosition;
out vec3 vViewNormal;
out vec2 vUV;
#ifdef BTF_TANGENTS
in vec4 tangent;
out vec4 vViewTangent;
#endif

void main() {
    vUV = uv;
    if (uProbe >= 1) {
        vViewPosition = vec3(position.xy, 0.0);
        vViewNormal = vec3(0.0, 0.0, 1.0);
        vUV = 0.5 * position.xy + 0.5;
        gl_Position = vec4(position.xy, 0.0, 1.0);
        return;
    }
    vec4 mv = modelViewMatrix * vec4(position, 1.0);
    vViewPosition = mv.xyz;
    vViewNormal = normalMatrix * normal;
#ifdef BTF_TANGENTS
    vViewTangent = vec4(normalize((modelViewMatrix * vec4(tangent.xyz, 0.0)).xyz), tangent.w);
#endif
    gl_Position = projectionMatrix * mv;
}
