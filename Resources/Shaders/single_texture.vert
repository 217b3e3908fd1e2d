#version 330 core
// ColonTexture: single-texture seam-free variant, vertex stage (beyond the paper).
// Passes three copies of the circumference coordinate a third of a turn apart: sA = U / 2 in
// [0, 1), which jumps at the U = 0/2 seam, sB = fract(U / 2 + 1/3) and sC = fract(U / 2 + 2/3),
// which jump a third and two thirds of the way round. A triangle spans less than a third of a
// turn, so at most one copy jumps inside it; the fragment stage uses one of the two that do not
// (after Tarini 2012, "Cylindrical and toroidal parameterizations without vertex seams", with a
// third copy so the choice needs no derivatives). One ordinary periodic texture wraps without
// mirroring.
//
// Attributes: position, normal, textureCoordinates (U, V). Uniforms as two_texture.vert.

uniform mat4 modelViewProjection;
uniform mat4 modelView;
uniform mat3 normalMatrix;
uniform float vRepeats;

in vec3 position;
in vec3 normal;
in vec2 textureCoordinates;

out vec4 colontextureSeamST;
out vec3 normalVC;
out vec3 positionVC;

// BEGIN colontexture vertex functions
// (sA, sB, sC, t): the three circumference coordinates and the repeated V.
vec4 colontextureSeamCoordinates(vec2 uv, float repeats)
{
  float a = 0.5 * uv.x;
  return vec4(a, fract(a + 1.0 / 3.0), fract(a + 2.0 / 3.0), uv.y * repeats);
}
// END colontexture vertex functions

void main()
{
  colontextureSeamST = colontextureSeamCoordinates(textureCoordinates, vRepeats);
  normalVC = normalize(normalMatrix * normal);
  positionVC = (modelView * vec4(position, 1.0)).xyz;
  gl_Position = modelViewProjection * vec4(position, 1.0);
}
