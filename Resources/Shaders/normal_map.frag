#version 330 core
// ColonTexture: the two-texture shading plus the baked normal map (paper 2.2), fragment stage.
// A texel holds the high-resolution surface's unit normal as components along (T, B, N), mapped
// from [-1, 1] onto [0, 1]: T, B, N are the interpolated tangent, bitangent and normal,
// re-orthonormalised here exactly as the bake did (N; T made orthogonal to N; B to both).
//
// Uniforms: texture1, texture2 (the strip pair, as two_texture.frag), normalMap (the atlas,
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
// The atlas coordinate that does not jump inside this triangle: where neither copy jumps they
// keep sB = fract(sA + 1/2) exactly and sA serves; elsewhere the smooth one is near 1/2 (the
// decision of single_texture.frag, no derivatives needed). sB - 1/2 addresses the same texel as sA.
vec2 colontextureAtlasLookup(vec3 st)
{
  float gap = abs(fract(st.x + 0.5) - st.y);
  bool consistent = min(gap, 1.0 - gap) < 1e-3;
  bool useA = consistent || abs(st.x - 0.5) <= abs(st.y - 0.5);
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
  vec3 c = texture(normalMap, atlas).rgb * 2.0 - 1.0;
  return normalize(c.x * T + c.y * B + c.z * N);
}
// END colontexture fragment functions

void main()
{
  vec3 n = colontextureMappedNormal(normalMap, colontextureAtlasST, normalVC, colontextureTangentVC,
                                    colontextureBitangentVC);
  float lambert = abs(dot(n, normalize(-positionVC))); // headlight, as on an endoscope
  vec3 albedo = texture(texture1, colontextureUV1).rgb + texture(texture2, colontextureUV2).rgb;
  fragmentColour = vec4(albedo * (0.15 + 0.85 * lambert), 1.0);
}
