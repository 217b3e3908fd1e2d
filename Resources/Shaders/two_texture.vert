#version 330 core
// ColonTexture: two-texture rotated-U shading, vertex stage.
// Input texture coordinates are (U, V) with U in [0, 2) around the colon and V in [0, 1] along
// it, as stored in colon.vtp (TextureCoordinates) and exported meshes. The vertex stage turns U
// into the mirrored U1 (eq. 11) and the rotated U2 (eq. 12); both are continuous across the
// U = 0/2 seam, so per-vertex interpolation is seam-free.
//
// Attributes: position (model mm), normal, textureCoordinates (U, V).
// Uniforms:   modelViewProjection, modelView, normalMatrix, vRepeats (texture repeats along V).

uniform mat4 modelViewProjection;
uniform mat4 modelView;
uniform mat3 normalMatrix;
uniform float vRepeats;

in vec3 position;
in vec3 normal;
in vec2 textureCoordinates;

out vec2 colontextureUV1;
out vec2 colontextureUV2;
out vec3 normalVC;
out vec3 positionVC;

// BEGIN colontexture vertex functions
// (U1, U2) of eq. 11-12 for U in [0, 2).
vec2 colontextureMirroredU(float u)
{
  float u1 = (u < 1.0) ? u : 2.0 - u;
  float u2 = (u <= 0.5) ? u + 0.5 : ((u < 1.5) ? 1.5 - u : u - 1.5);
  return vec2(u1, u2);
}
// END colontexture vertex functions

void main()
{
  vec2 mirrored = colontextureMirroredU(textureCoordinates.x);
  float t = textureCoordinates.y * vRepeats;
  colontextureUV1 = vec2(mirrored.x, t);
  colontextureUV2 = vec2(mirrored.y, t);
  normalVC = normalize(normalMatrix * normal);
  positionVC = (modelView * vec4(position, 1.0)).xyz;
  gl_Position = modelViewProjection * vec4(position, 1.0);
}
