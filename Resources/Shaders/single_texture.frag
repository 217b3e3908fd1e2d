#version 330 core
// ColonTexture: single-texture seam-free variant, fragment stage (beyond the paper).
// Chooses per fragment a circumference coordinate that does not jump inside this triangle.
//
// Uniforms: colonTexture (periodic in s and t, GL_REPEAT).

uniform sampler2D colonTexture;

in vec4 colontextureSeamST;
in vec3 normalVC;
in vec3 positionVC;

out vec4 fragmentColour;

// BEGIN colontexture fragment functions
// How far y is from fract(x + 1/3), round the circle: 0 where two copies agree (neither jumps here).
float colontextureSeamGap(float x, float y)
{
  float d = abs(fract(x + 1.0 / 3.0) - y);
  return min(d, 1.0 - d);
}

vec3 colontextureSeamless(sampler2D image, vec4 st)
{
  // The copy that jumps inside this triangle (at most one) disagrees with both others; the other
  // two agree at every fragment, the jumping one's midpoint included. sA serves unless it disagrees
  // with both sB and sC (it jumps here): then sB - 1/3 addresses the same texel. No derivatives:
  // the choice holds however small the triangles are on screen. Plain texture() (not textureGrad or
  // textureLod with per-pixel gradients, which Mesa's llvmpipe resolves per 2 x 2 quad): only a
  // pixel quad straddling the seam line itself sees the one-turn step and takes a coarse mip level.
  bool aJumps = colontextureSeamGap(st.x, st.y) > 1e-3 && colontextureSeamGap(st.z, st.x) > 1e-3;
  return texture(image, vec2(aJumps ? st.y - 1.0 / 3.0 : st.x, st.w)).rgb;
}
// END colontexture fragment functions

void main()
{
  vec3 n = normalize(normalVC);
  float lambert = abs(dot(n, normalize(-positionVC)));
  fragmentColour = vec4(colontextureSeamless(colonTexture, colontextureSeamST) * (0.15 + 0.85 * lambert), 1.0);
}
