use super::*;
use wgpu::DeviceType::{Cpu, DiscreteGpu};

#[test]
fn subgroup_kernels_for_cpu_adapters_or_when_forced() {
    let policy = |device, has8, forced| VariantPolicy::new(device, has8, forced).subgroups;
    assert!(policy(Cpu, true, None));
    assert!(!policy(Cpu, false, None));
    assert!(!policy(DiscreteGpu, true, None));
    assert!(policy(DiscreteGpu, true, Some(GemmVariant::SUBGROUP)));
    let gpu = VariantPolicy::new(DiscreteGpu, true, None);
    let cpu = VariantPolicy::new(Cpu, false, None);
    let llvmpipe = VariantPolicy::new(Cpu, true, None);
    let forced = VariantPolicy::new(Cpu, true, Some(GemmVariant::SUBGROUP));
    let llvmpipe_batch_8 = VariantPolicy {
        batch: 8,
        ..llvmpipe
    };
    use GemmVariant as V;
    // (policy, m, n, k, the variant chosen)
    let cases = [
        (gpu, 135, 80, 480, V::TILED),
        (gpu, 135, 24, 480, V::TILED),
        (gpu, 135, 7, 480, V::SCALAR),
        // A GPU's workgroup tiles whatever the rows (the tuner measures it there).
        (gpu, 6, 1152, 192, V::TILED),
        (cpu, 135, 80, 480, V::VEC4_WIDE),
        (cpu, 135, 24, 480, V::VEC4_NARROW),
        (llvmpipe, 135, 80, 480, V::SUBGROUP_TEXTURE),
        (llvmpipe, 135, 96, 16, V::SUBGROUP),
        (forced, 135, 80, 480, V::SUBGROUP),
        // Few rows per submission: lanes along the columns; not where the batch gives more
        // rows, nor where forced.
        (llvmpipe, 6, 1152, 192, V::VEC4_COLUMNS),
        (cpu, 8, 192, 1152, V::VEC4_COLUMNS),
        (cpu, 9, 192, 1152, V::VEC4_WIDE),
        (llvmpipe_batch_8, 6, 1152, 192, V::SUBGROUP),
        (forced, 6, 1152, 192, V::SUBGROUP),
    ];
    for (policy, m, n, k, want) in cases {
        assert_eq!(V::choose(m, n, k, policy), want, "m {m}, n {n}, k {k}");
    }
}

#[test]
fn the_batch_multiplies_rows_and_the_residual_is_indexed_as_asked() {
    let op = GemmOp {
        p: GemmParams {
            m: 6,
            n: 8,
            k: 4,
            ..Default::default()
        },
        act: Act::Silu,
        residual: Residual::PerImage { rows: 6 },
        norm: false,
        variant: GemmVariant::VEC4_NARROW,
    };
    let p = op.params(Batch::of(3));
    assert_eq!((p.m, p.residual_rows), (18, 6));
    assert_eq!(op.flops_per_image(), 2 * 6 * 8 * 4);
    assert_eq!(
        op.pipeline().constants,
        vec![("ACT", 1), ("NORM", 0), ("SHORTCUT", 0)]
    );
}
