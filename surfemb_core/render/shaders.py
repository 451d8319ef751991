"""GLSL 3.30 sources of the renderer (kept as strings so that no data files need installing).

Vertex inputs (object frame, mm): ``in_pos`` (3), ``in_normal`` (3), ``in_color`` (3, RGB in
[0, 1]), ``in_uv`` (2). Uniforms: ``R`` (mat3) and ``t`` (vec3) map object to camera frame (mm),
``P`` (mat4) maps camera frame to clip space (OpenCV K with the +0.5 px shift, y flipped).
"""

MAX_LIGHTS = 8

OBJECT_VS = """
#version 330
uniform mat3 R;
uniform vec3 t;
uniform mat4 P;
uniform vec3 center;
uniform float inv_radius;
in vec3 in_pos;
out vec3 v_coord;
out float v_z;
void main() {
    vec3 pc = R * in_pos + t;
    v_coord = (in_pos - center) * inv_radius;
    v_z = pc.z;
    gl_Position = P * vec4(pc, 1.0);
}
"""

# Attachment 0 (RGBA32F): normalised object coordinates, camera z (mm).
OBJECT_FS = """
#version 330
in vec3 v_coord;
in float v_z;
layout(location = 0) out vec4 out_coord;
void main() {
    out_coord = vec4(v_coord, v_z);
}
"""

SCENE_VS = """
#version 330
uniform mat3 R;
uniform vec3 t;
uniform mat4 P;
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
in vec2 in_uv;
out vec3 v_cam;
out vec3 v_normal;
out vec3 v_color;
out vec2 v_uv;
void main() {
    vec3 pc = R * in_pos + t;
    v_cam = pc;
    v_normal = R * in_normal;
    v_color = in_color;
    v_uv = in_uv;
    gl_Position = P * vec4(pc, 1.0);
}
"""

# Attachment 0 (RGBA8): shaded colour. Attachment 1 (RGBA32F): instance index + 1, camera z (mm).
SCENE_FS = f"""
#version 330
#define MAX_LIGHTS {MAX_LIGHTS}
uniform int n_lights;
uniform vec3 light_pos[MAX_LIGHTS];
uniform vec3 light_col[MAX_LIGHTS];
uniform vec3 ambient;
uniform vec3 base_color;
uniform float specular;
uniform float shininess;
uniform int albedo_mode;   // 0: base colour, 1: vertex colour, 2: texture
uniform int flat_shading;
uniform float instance_id;
uniform sampler2D tex;
// Shadow map of one light (``shadow_light`` >= 0): RGBA32F, alpha = light-frame z (mm) of the
// nearest caster, 0 where none. ``shadow_V`` maps the camera frame to the light frame (mm),
// ``shadow_P`` the light frame to its clip space.
uniform int shadow_light;
uniform mat4 shadow_V;
uniform mat4 shadow_P;
uniform sampler2D shadow_tex;
uniform float shadow_bias_rel;
uniform float shadow_bias_mm;
in vec3 v_cam;
in vec3 v_normal;
in vec3 v_color;
in vec2 v_uv;
layout(location = 0) out vec4 out_rgb;
layout(location = 1) out vec4 out_id;
float shadow_visibility() {{
    vec4 pl = shadow_V * vec4(v_cam, 1.0);
    vec4 c = shadow_P * pl;
    if (c.w <= 0.0) {{
        return 1.0;
    }}
    vec2 uv = c.xy / c.w * 0.5 + 0.5;
    if (uv.x < 0.0 || uv.x > 1.0 || uv.y < 0.0 || uv.y > 1.0) {{
        return 1.0;
    }}
    vec2 texel = 1.0 / vec2(textureSize(shadow_tex, 0));
    float bias = shadow_bias_rel * pl.z + shadow_bias_mm;
    float lit = 0.0;
    for (int dx = -1; dx <= 1; ++dx) {{
        for (int dy = -1; dy <= 1; ++dy) {{
            float occ = texture(shadow_tex, uv + vec2(dx, dy) * texel).a;
            lit += (occ <= 0.0 || pl.z <= occ + bias) ? 1.0 : 0.0;
        }}
    }}
    return lit / 9.0;  // 3 x 3 percentage-closer filtering: soft shadow edges
}}
void main() {{
    vec3 albedo = base_color;
    if (albedo_mode == 1) {{
        albedo = v_color;
    }} else if (albedo_mode == 2) {{
        albedo = texture(tex, v_uv).rgb;
    }}
    vec3 n;
    if (flat_shading == 1) {{
        n = normalize(cross(dFdx(v_cam), dFdy(v_cam)));
    }} else {{
        n = normalize(v_normal);
    }}
    vec3 view = normalize(-v_cam);
    if (dot(n, view) < 0.0) {{
        n = -n;  // two-sided lighting
    }}
    vec3 col = ambient * albedo;
    float shadow_vis = shadow_light >= 0 ? shadow_visibility() : 1.0;
    for (int i = 0; i < n_lights; ++i) {{
        vec3 l = normalize(light_pos[i] - v_cam);
        float diff = max(dot(n, l), 0.0);
        vec3 h = normalize(l + view);
        float spec = diff > 0.0 ? pow(max(dot(n, h), 0.0), shininess) : 0.0;
        float vis = i == shadow_light ? shadow_vis : 1.0;
        col += vis * light_col[i] * (albedo * diff + vec3(specular * spec));
    }}
    out_rgb = vec4(clamp(col, 0.0, 1.0), 1.0);
    out_id = vec4(instance_id + 1.0, v_cam.z, 0.0, 1.0);
}}
"""
