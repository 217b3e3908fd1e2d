#version 330 core
// ColonTexture: two-texture rotated-U shading, fragment stage.
// Samples the two strip textures (black edges, detail strip in the middle) at U1 and U2 and
// adds them: the black regions contribute nothing, and each texture's mirror boundary falls
// where it is black and the other texture's detail strip is showing. The strips are sRGB whose
// windows sum to one in linear light: decode, add, encode (what a glTF engine's sum gives).
//
// Uniforms: texture1 (sampled at U1), texture2 (sampled at U2), both with GL_REPEAT along t.

uniform sampler2D texture1;
uniform sampler2D texture2;

in vec2 colontextureUV1;
in vec2 colontextureUV2;
in vec3 normalVC;
in vec3 positionVC;

out vec4 fragmentColour;

// BEGIN colontexture fragment functions
vec3 colontextureToLinear(vec3 c)
{
  return mix(c / 12.92, pow((c + 0.055) / 1.055, vec3(2.4)), step(vec3(0.04045), c));
}

vec3 colontextureToSRGB(vec3 c)
{
  c = clamp(c, 0.0, 1.0);
  return mix(c * 12.92, 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055, step(vec3(0.0031308), c));
}

vec3 colontextureTwoTexture(sampler2D first, sampler2D second, vec2 uv1, vec2 uv2)
{
  vec3 light = colontextureToLinear(texture(first, uv1).rgb) + colontextureToLinear(texture(second, uv2).rgb);
  return colontextureToSRGB(light);
}
// END colontexture fragment functions

void main()
{
  // headlight: the light sits at the camera, as on an endoscope
  vec3 n = normalize(normalVC);
  float lambert = abs(dot(n, normalize(-positionVC)));
  vec3 albedo = colontextureTwoTexture(texture1, texture2, colontextureUV1, colontextureUV2);
  fragmentColour = vec4(albedo * (0.15 + 0.85 * lambert), 1.0);
}
