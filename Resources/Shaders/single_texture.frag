#version 330 core
// ColonTexture: single-texture seam-free variant, fragment stage (beyond the paper).
// Chooses per fragment the circumference coordinate whose screen-space derivative is smaller
// (the other one jumps inside this triangle) and samples at the mip level of that coordinate's
// derivatives, so mip-mapping does not see the jump either. sB - 1/2 addresses the same texel as sA.
//
// Uniforms: colonTexture (periodic in s and t, GL_REPEAT).

uniform sampler2D colonTexture;

in vec3 colontextureSeamST;
in vec3 normalVC;
in vec3 positionVC;

out vec4 fragmentColour;

// BEGIN colontexture fragment functions
vec3 colontextureSeamless(sampler2D image, vec3 st)
{
  vec2 gradA = vec2(dFdx(st.x), dFdy(st.x));
  vec2 gradB = vec2(dFdx(st.y), dFdy(st.y));
  vec2 gradT = vec2(dFdx(st.z), dFdy(st.z));
  // Where neither coordinate jumps inside the triangle, the interpolated values keep
  // sB = fract(sA + 1/2) exactly: use sA there. Elsewhere one of them jumps, and its
  // derivative is the far larger one.
  float gap = abs(fract(st.x + 0.5) - st.y);
  bool consistent = min(gap, 1.0 - gap) < 1e-3;
  bool useA = consistent || dot(gradA, gradA) <= dot(gradB, gradB);
  float s = useA ? st.x : st.y - 0.5;
  vec2 gradS = useA ? gradA : gradB;
  // mip level from the chosen coordinate's own derivatives (not from differences across the
  // pixel quad, which may mix the two coordinates at the seam)
  vec2 size = vec2(textureSize(image, 0));
  vec2 dx = vec2(gradS.x, gradT.x) * size;
  vec2 dy = vec2(gradS.y, gradT.y) * size;
  float lod = 0.5 * log2(max(max(dot(dx, dx), dot(dy, dy)), 1e-12));
  return textureLod(image, vec2(s, st.z), max(lod, 0.0)).rgb;
}
// END colontexture fragment functions

void main()
{
  vec3 n = normalize(normalVC);
  float lambert = abs(dot(n, normalize(-positionVC)));
  fragmentColour = vec4(colontextureSeamless(colonTexture, colontextureSeamST) * (0.15 + 0.85 * lambert), 1.0);
}
