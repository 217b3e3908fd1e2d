#version 330 core
// ColonTexture: single-texture seam-free variant, fragment stage (beyond the paper).
// Chooses per fragment the circumference coordinate that does not jump inside this triangle.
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
  // Where neither coordinate jumps inside the triangle, the interpolated values keep
  // sB = fract(sA + 1/2) exactly: use sA there. Elsewhere one of them jumps (across 0/1) while
  // the other is smooth and, being half a turn away from its own jump, close to 1/2: use that one.
  // The decision needs no derivatives, so it holds however small the triangles are on screen.
  float gap = abs(fract(st.x + 0.5) - st.y);
  bool consistent = min(gap, 1.0 - gap) < 1e-3;
  bool useA = consistent || abs(st.x - 0.5) <= abs(st.y - 0.5);
  // sB - 1/2 addresses the same texel as sA. Plain texture() (not textureGrad/textureLod with
  // per-pixel gradients, which Mesa's llvmpipe resolves per 2 x 2 quad and gets wrong): only a
  // pixel quad straddling the seam line itself sees the one-turn step and takes a coarse mip level.
  return texture(image, vec2(useA ? st.x : st.y - 0.5, st.z)).rgb;
}
// END colontexture fragment functions

void main()
{
  vec3 n = normalize(normalVC);
  float lambert = abs(dot(n, normalize(-positionVC)));
  fragmentColour = vec4(colontextureSeamless(colonTexture, colontextureSeamST) * (0.15 + 0.85 * lambert), 1.0);
}
