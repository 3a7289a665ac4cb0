//! Every WGSL file parses and validates with naga, no GPU needed.

use thermalloc::gpu::kernel::with_prelude;
use thermalloc::kernels::sources;

#[test]
fn every_shader_parses_and_validates() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    let on_disk = std::fs::read_dir(&dir).unwrap().count();
    // Every kernel file is compiled, plus the common prelude.
    let all = sources();
    assert_eq!(
        on_disk,
        all.len() + 1,
        "a shader file is not listed in kernels::sources"
    );
    for (name, source) in &all {
        let text = with_prelude(source);
        let module = naga::front::wgsl::parse_str(&text)
            .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(&text)));
        naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::all(),
        )
        .validate(&module)
        .unwrap_or_else(|e| panic!("{name}: {e:?}"));
        assert!(!module.entry_points.is_empty(), "{name} has no entry point");
    }
}
