#version 330 core
// ColonTexture: the two-texture shading plus the baked normal map (paper 2.2), fragment stage.
// A texel holds the high-resolution surface's unit normal as components along (T, B, N), mapped
// from [-1, 1] onto [0, 1]: T, B, N are the interpolated tangent, bitangent and normal,
// re-orthonormalised here exactly as the bake did (N; T made orthogonal to N; B to both).
//
// Uniforms: texture1, texture2 (the strip pair, summed in linear light as two_texture.frag), normalMap (the atlas,
//           GL_REPEAT along s; t stays inside [0, 1]).

uniform sampler2D texture1;
uniform sampler2D texture2;
uniform sampler2D normalMap;

in vec2 colontextureUV1;
in vec2 colontextureUV2;
in vec3 colontextureAtlasST;
in vec3 colontextureTangentVC;
in vec3 colontextureBitangentVC;
in vec3 normalVC;
in vec3 positionVC;

out vec4 fragmentColour;

// BEGIN colontexture fragment functions
// The atlas coordinate that does not jump inside this triangle. Where neither copy jumps they keep
// sB = fract(sA + 1/2) exactly and sA serves. Elsewhere the copy that changes less across the pixel
// is the smooth one: a copy that jumps inside a triangle sweeps the whole atlas across it (and
// passes through 1/2 on the way, so single_texture.frag's nearest-to-1/2 rule would pick it on a
// thin line there; a normal map shows that line, a colour texture hardly). sB - 1/2 addresses the
// same texel as sA.
vec2 colontextureAtlasLookup(vec3 st)
{
  float gap = abs(fract(st.x + 0.5) - st.y);
  bool consistent = min(gap, 1.0 - gap) < 1e-3;
  bool useA = consistent || fwidth(st.x) <= fwidth(st.y);
  return vec2(useA ? st.x : st.y - 0.5, st.z);
}

// The mapped normal (unit, in the frame n, t, b are given in).
vec3 colontextureMappedNormal(sampler2D normalMap, vec3 st, vec3 n, vec3 t, vec3 b)
{
  vec3 N = normalize(n);
  vec3 T = normalize(t - dot(t, N) * N);
  vec3 B = normalize(b - dot(b, N) * N - dot(b, T) * T);
  vec2 atlas = colontextureAtlasLookup(st);
  float rows = float(textureSize(normalMap, 0).y);
  atlas.y = clamp(atlas.y, 0.5 / rows, 1.0 - 0.5 / rows); // the atlas's ends do not wrap onto each other
  // the mip level from the derivatives of whichever copy is smooth here (each is, away from its own jump):
  // a pixel quad on the cut then filters like its neighbours instead of taking the coarsest level
  float ax = dFdx(st.x), ay = dFdy(st.x), bx = dFdx(st.y), by = dFdy(st.y);
  vec2 dx = vec2(abs(ax) < abs(bx) ? ax : bx, dFdx(st.z));
  vec2 dy = vec2(abs(ay) < abs(by) ? ay : by, dFdy(st.z));
  vec3 c = textureGrad(normalMap, atlas, dx, dy).rgb * 2.0 - 1.0;
  return normalize(c.x * T + c.y * B + c.z * N);
}
// END colontexture fragment functions

void main()
{
  vec3 n = colontextureMappedNormal(normalMap, colontextureAtlasST, normalVC, colontextureTangentVC,
                                    colontextureBitangentVC);
  float lambert = abs(dot(n, normalize(-positionVC))); // headlight, as on an endoscope
  vec3 albedo = pow(pow(texture(texture1, colontextureUV1).rgb, vec3(2.2)) + pow(texture(texture2, colontextureUV2).rgb,
                    vec3(2.2)), vec3(1.0 / 2.2)); // linear light (two_texture.frag has the exact sRGB curve)
  fragmentColour = vec4(albedo * (0.15 + 0.85 * lambert), 1.0);
}
