#version 330 core
// ColonTexture: single-texture seam-free variant, vertex stage (beyond the paper).
// Passes two copies of the circumference coordinate: sA = U / 2 in [0, 1), which jumps at the
// U = 0/2 seam, and sB = fract(U / 2 + 1/2), which jumps half way round instead. Each triangle is
// smooth in at least one of them; the fragment stage picks it (Tarini 2012, "Cylindrical and
// toroidal parameterizations without vertex seams"). One ordinary periodic texture wraps
// without mirroring.
//
// Attributes: position, normal, textureCoordinates (U, V). Uniforms as two_texture.vert.

uniform mat4 modelViewProjection;
uniform mat4 modelView;
uniform mat3 normalMatrix;
uniform float vRepeats;

in vec3 position;
in vec3 normal;
in vec2 textureCoordinates;

out vec3 colontextureSeamST;
out vec3 normalVC;
out vec3 positionVC;

// BEGIN colontexture vertex functions
// (sA, sB, t): the two circumference coordinates and the repeated V.
vec3 colontextureSeamCoordinates(vec2 uv, float repeats)
{
  float a = 0.5 * uv.x;
  return vec3(a, fract(a + 0.5), uv.y * repeats);
}
// END colontexture vertex functions

void main()
{
  colontextureSeamST = colontextureSeamCoordinates(textureCoordinates, vRepeats);
  normalVC = normalize(normalMatrix * normal);
  positionVC = (modelView * vec4(position, 1.0)).xyz;
  gl_Position = modelViewProjection * vec4(position, 1.0);
}
