"""GLSL programs of the renderer (OpenGL 3.3 core): a depth-only shadow pass and a shaded pass.

Shading is done in linear light and written as sRGB. The shaded pass lights every surface with a
hemisphere ambient term (sky above, ground bounce below) and one directional key light with a
Blinn-Phong highlight; the key light is attenuated by a percentage-closer filtered shadow map
(Reeves, Salesin and Cook 1987) whose 16 Poisson-disc taps, each a bilinear 2x2 depth comparison,
give the shadow a soft edge. Surfaces are lit on the side they are seen from (the normal flips on
back faces), and the cloth's back faces take the back colour. Planes get a box-filtered checker
(anti-aliased at any distance) and fade into the background towards the far end of the ground.
"""

SHADOW_VERTEX = """
#version 330
uniform mat4 light_view_proj;
uniform mat4 model;
in vec3 in_position;
void main() {
    gl_Position = light_view_proj * model * vec4(in_position, 1.0);
}
"""

SHADOW_FRAGMENT = """
#version 330
void main() {}
"""

SURFACE_VERTEX = """
#version 330
uniform mat4 view_proj;
uniform mat4 model;            // rigid: its 3x3 part turns normals too
in vec3 in_position;
in vec3 in_normal;
out vec3 v_position;
out vec3 v_local;
out vec3 v_normal;
void main() {
    v_local = in_position;
    vec4 world = model * vec4(in_position, 1.0);
    v_position = world.xyz;
    v_normal = mat3(model) * in_normal;
    gl_Position = view_proj * world;
}
"""

SURFACE_FRAGMENT = """
#version 330
const int CLOTH = 0;
const int SOLID = 1;
const int GROUND = 2;

uniform int surface;
uniform vec3 front_color;      // linear RGB
uniform vec3 back_color;       // linear RGB, cloth only
uniform vec3 background;       // linear RGB
uniform vec3 eye;
uniform vec3 up;
uniform vec3 light_direction;  // unit, towards the light
uniform float key_strength;
uniform vec3 sky_ambient;
uniform vec3 ground_ambient;
uniform float specular;
uniform float shininess;

uniform bool shadows;
uniform sampler2DShadow shadow_map;
uniform mat4 light_view_proj;
uniform float shadow_radius;   // filter radius in shadow-map texture coordinates
uniform float normal_offset;   // [m] lookup moved along the normal against self-shadowing
uniform float depth_bias;      // in shadow-map depth units

// Planes, in their own frame (the checker moves with a moving plane):
uniform vec3 ground_origin;    // centre of the drawn square
uniform vec3 ground_u;         // unit axes spanning the plane
uniform vec3 ground_v;
uniform float checker_size;    // [m]
uniform float checker_contrast;
uniform float fade_start;      // [m] from ground_origin
uniform float fade_end;

in vec3 v_position;
in vec3 v_local;
in vec3 v_normal;
out vec4 f_color;

const vec2 POISSON[16] = vec2[](
    vec2(-0.94201624, -0.39906216), vec2(0.94558609, -0.76890725),
    vec2(-0.09418410, -0.92938870), vec2(0.34495938, 0.29387760),
    vec2(-0.91588581, 0.45771432), vec2(-0.81544232, -0.87912464),
    vec2(-0.38277543, 0.27676845), vec2(0.97484398, 0.75648379),
    vec2(0.44323325, -0.97511554), vec2(0.53742981, -0.47373420),
    vec2(-0.26496911, -0.41893023), vec2(0.79197514, 0.19090188),
    vec2(-0.24188840, 0.99706507), vec2(-0.81409955, 0.91437590),
    vec2(0.19984126, 0.78641367), vec2(0.14383161, -0.14100790)
);

float lit_fraction(vec3 p, vec3 n) {
    vec4 s = light_view_proj * vec4(p + n * normal_offset, 1.0);
    vec3 c = s.xyz / s.w * 0.5 + 0.5;
    if (c.x < 0.0 || c.x > 1.0 || c.y < 0.0 || c.y > 1.0 || c.z > 1.0) {
        return 1.0;
    }
    float lit = 0.0;
    for (int i = 0; i < 16; ++i) {
        lit += texture(shadow_map, vec3(c.xy + POISSON[i] * shadow_radius, c.z - depth_bias));
    }
    return lit / 16.0;
}

// Checker of unit squares, box-filtered over the pixel's footprint (I. Quilez, "filterable
// procedurals"): 0 or 1 inside squares, the average where a pixel covers many.
float checker(vec2 p) {
    vec2 w = fwidth(p) + 1e-4;
    vec2 i = 2.0 * (abs(fract((p - 0.5 * w) * 0.5) - 0.5) - abs(fract((p + 0.5 * w) * 0.5) - 0.5)) / w;
    return 0.5 - 0.5 * i.x * i.y;
}

void main() {
    vec3 n = normalize(v_normal);
    vec3 base = front_color;
    if (!gl_FrontFacing) {  // lit from the side it is seen from: open meshes and the cloth's back
        n = -n;
        base = surface == CLOTH ? back_color : front_color;
    }
    if (surface == GROUND) {
        vec3 d = v_local - ground_origin;
        vec2 uv = vec2(dot(d, ground_u), dot(d, ground_v)) / checker_size;
        base *= 1.0 - checker_contrast * checker(uv);
    }
    vec3 to_eye = normalize(eye - v_position);
    float lit = shadows ? lit_fraction(v_position, n) : 1.0;
    float diffuse = max(dot(n, light_direction), 0.0);
    vec3 halfway = normalize(light_direction + to_eye);
    float highlight = diffuse > 0.0 ? specular * pow(max(dot(n, halfway), 0.0), shininess) : 0.0;
    vec3 ambient = mix(ground_ambient, sky_ambient, 0.5 + 0.5 * dot(n, up));
    vec3 color = base * (ambient + key_strength * diffuse * lit) + vec3(highlight * lit);
    if (surface == GROUND) {
        float r = length(v_local - ground_origin);
        color = mix(color, background, smoothstep(fade_start, fade_end, r));
    }
    f_color = vec4(pow(clamp(color, 0.0, 1.0), vec3(1.0 / 2.2)), 1.0);
}
"""
