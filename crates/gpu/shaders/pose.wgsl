// The pose step of §3, one invocation per image: position·std + mean; the rotation output made
// a unit quaternion (w, x, y, z) on the w ≥ 0 hemisphere (log quaternions exponentiated first).
// out is [batch, 7]: x, y, z, qw, qx, qy, qz.

struct PoseParams {
    batch: u32,
    // 0: quaternion (4 outputs), 1: log quaternion (3 outputs).
    log_quaternion: u32,
    _pad0: u32,
    _pad1: u32,
    position_mean: vec4<f32>,
    position_std: vec4<f32>,
}

@group(0) @binding(0) var<uniform> p: PoseParams;
@group(0) @binding(1) var<storage, read> position: array<real>;
@group(0) @binding(2) var<storage, read> rotation: array<real>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(64)
fn pose(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_id) lid: vec3<u32>) {
    let b = flat_id(wid, nwg, lid);
    if (b >= p.batch) {
        return;
    }
    for (var i = 0u; i < 3u; i++) {
        out[b * 7u + i] = f32(position[b * 3u + i]) * p.position_std[i] + p.position_mean[i];
    }
    var q: vec4<f32>;
    if (p.log_quaternion != 0u) {
        let v = vec3<f32>(f32(rotation[b * 3u]), f32(rotation[b * 3u + 1u]), f32(rotation[b * 3u + 2u]));
        let angle = length(v);
        if (angle == 0.0) {
            q = vec4<f32>(1.0, 0.0, 0.0, 0.0);
        } else {
            q = vec4<f32>(cos(angle), v * (sin(angle) / angle));
        }
    } else {
        q = vec4<f32>(f32(rotation[b * 4u]), f32(rotation[b * 4u + 1u]), f32(rotation[b * 4u + 2u]),
                      f32(rotation[b * 4u + 3u]));
    }
    let len = length(q);
    if (len == 0.0) {
        q = vec4<f32>(1.0, 0.0, 0.0, 0.0);
    } else {
        q = q / len * select(1.0, -1.0, q.x < 0.0);
    }
    for (var i = 0u; i < 4u; i++) {
        out[b * 7u + 3u + i] = q[i];
    }
}
