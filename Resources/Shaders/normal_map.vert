#version 330 core
// ColonTexture: the two-texture shading plus the baked normal map (paper 2.2), vertex stage.
// The normal map is a unique atlas over (U, V) (columns: U in [0, 2), rows: V in [0, 1], row 0 =
// the rectum, uploaded as the PNG's rows in file order so row 0 is at t = 0). It cannot use the
// mirrored two-texture trick, so its wrap at U = 0/2 is handled as in single_texture.vert: two
// copies of the circumference coordinate, sA = U / 2 and sB = fract(U / 2 + 1/2); the fragment
// stage picks the one that does not jump inside the triangle.
//
// Attributes: position (mm), normal, tangent (colon.vtp's Tangents: along increasing U),
//             bitangent (Bitangents: along increasing V), textureCoordinates (U, V).
// Uniforms:   modelViewProjection, modelView, normalMatrix, vRepeats (as two_texture.vert).

uniform mat4 modelViewProjection;
uniform mat4 modelView;
uniform mat3 normalMatrix;
uniform float vRepeats;

in vec3 position;
in vec3 normal;
in vec3 tangent;
in vec3 bitangent;
in vec2 textureCoordinates;

out vec2 colontextureUV1;
out vec2 colontextureUV2;
out vec3 colontextureAtlasST;
out vec3 colontextureTangentVC;
out vec3 colontextureBitangentVC;
out vec3 normalVC;
out vec3 positionVC;

// BEGIN colontexture vertex functions
// (sA, sB, V): the atlas's two circumference coordinates and V (the atlas does not repeat).
vec3 colontextureAtlasCoordinates(vec2 uv)
{
  float a = 0.5 * uv.x;
  return vec3(a, fract(a + 0.5), uv.y);
}
// END colontexture vertex functions

void main()
{
  float u1 = (textureCoordinates.x < 1.0) ? textureCoordinates.x : 2.0 - textureCoordinates.x;
  float u = textureCoordinates.x;
  float u2 = (u <= 0.5) ? u + 0.5 : ((u < 1.5) ? 1.5 - u : u - 1.5);
  float t = textureCoordinates.y * vRepeats;
  colontextureUV1 = vec2(u1, t);
  colontextureUV2 = vec2(u2, t);
  colontextureAtlasST = colontextureAtlasCoordinates(textureCoordinates);
  colontextureTangentVC = normalMatrix * tangent;
  colontextureBitangentVC = normalMatrix * bitangent;
  normalVC = normalMatrix * normal;
  positionVC = (modelView * vec4(position, 1.0)).xyz;
  gl_Position = modelViewProjection * vec4(position, 1.0);
}
