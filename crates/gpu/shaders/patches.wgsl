// Patch-First's rearrangement, vit-pytorch's Rearrange('b c (h p1) (w p2) -> b (h w) (p1 p2 c)')
// on an NHWC feature map: token t = gy·(w/p2) + gx holds element (i·p2 + j)·C + c = pixel
// (gy·p1 + i, gx·p2 + j), channel c. One output number per invocation (a gather).

struct PatchParams {
    batch: u32,
    height: u32,
    width: u32,
    channels: u32,
    patch_h: u32,
    patch_w: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: PatchParams;
@group(0) @binding(1) var<storage, read> x: array<real>;
@group(0) @binding(2) var<storage, read_write> out: array<real>;

@compute @workgroup_size(64)
fn patches(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_id) lid: vec3<u32>) {
    let id = flat_id(wid, nwg, lid);
    if (id >= p.batch * p.height * p.width * p.channels) {
        return;
    }
    let width = p.patch_h * p.patch_w * p.channels;
    let e = id % width;
    let token = id / width;
    let grid_w = p.width / p.patch_w;
    let tokens = (p.height / p.patch_h) * grid_w;
    let t = token % tokens;
    let b = token / tokens;
    let c = e % p.channels;
    let j = (e / p.channels) % p.patch_w;
    let i = e / (p.channels * p.patch_w);
    let y = (t / grid_w) * p.patch_h + i;
    let xx = (t % grid_w) * p.patch_w + j;
    out[id] = x[((b * p.height + y) * p.width + xx) * p.channels + c];
}
