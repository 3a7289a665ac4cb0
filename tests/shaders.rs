//! Every WGSL module parses and validates with naga, and each kernel's Rust side matches its
//! shader (reflected with naga, no GPU needed): the params struct has the WGSL struct's size,
//! field names and offsets, and the bindings Rust binds are the ones the entry point uses, with
//! the same access. Each module is checked in both precisions (`real` as f32 and as f16).

use std::collections::{BTreeMap, BTreeSet};
use thermalloc::gpu::kernels::preprocess::FrameInfo;
use thermalloc::gpu::kernels::{catalogue, shaders, Interface, ParamsLayout};
use thermalloc::gpu::pipeline::{Access, Shader};
use thermalloc::gpu::Precision;

const PRECISIONS: [Precision; 2] = [Precision::F32, Precision::F16];

fn parse(name: &str, text: &str) -> (naga::Module, naga::valid::ModuleInfo) {
    let module = naga::front::wgsl::parse_str(text)
        .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(text)));
    let info = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    )
    .validate(&module)
    .unwrap_or_else(|e| panic!("{name}: {e:?}"));
    (module, info)
}

fn entry_points(text: &str) -> BTreeSet<String> {
    let module = naga::front::wgsl::parse_str(text).expect("parses");
    module.entry_points.iter().map(|e| e.name.clone()).collect()
}

/// The WGSL struct's (size, [(member, offset)]).
fn wgsl_struct(
    module: &naga::Module,
    ty: naga::Handle<naga::Type>,
) -> (usize, Vec<(String, usize)>) {
    match &module.types[ty].inner {
        naga::TypeInner::Struct { members, span } => (
            *span as usize,
            members
                .iter()
                .map(|m| (m.name.clone().unwrap_or_default(), m.offset as usize))
                .collect(),
        ),
        other => panic!("expected a struct, found {other:?}"),
    }
}

fn assert_layout(
    what: &str,
    rust: &ParamsLayout,
    module: &naga::Module,
    ty: naga::Handle<naga::Type>,
) {
    let name = module.types[ty].name.clone().unwrap_or_default();
    assert_eq!(name, rust.wgsl_name, "{what}: WGSL struct name");
    let (size, fields) = wgsl_struct(module, ty);
    let rust_fields: Vec<(String, usize)> = rust
        .fields
        .iter()
        .map(|&(n, o)| (n.to_string(), o))
        .collect();
    assert_eq!(fields, rust_fields, "{what}: fields and offsets of {name}");
    assert_eq!(size, rust.size, "{what}: size of {name}");
}

#[test]
fn every_shader_file_is_a_module_that_validates() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    let on_disk: BTreeSet<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    let mut compiled: BTreeSet<String> = shaders()
        .iter()
        .map(|s| format!("{}.wgsl", s.name))
        .collect();
    compiled.insert("common.wgsl".into());
    assert_eq!(
        on_disk, compiled,
        "shader files against the modules the kernels compile"
    );
    for shader in shaders() {
        for precision in PRECISIONS {
            let (module, _) = parse(shader.name, &shader.text(precision));
            assert!(
                !module.entry_points.is_empty(),
                "{} has no entry point",
                shader.name
            );
        }
    }
}

/// The entry points a module adds to the parts before it (a subgroup module's own ones).
fn own_entry_points(shader: &Shader) -> BTreeSet<String> {
    let all = entry_points(&shader.text(Precision::F32));
    let (_, before) = shader.parts.split_last().expect("a part");
    let mut earlier = Precision::F32.header().to_string() + thermalloc::gpu::pipeline::COMMON;
    for part in before {
        earlier.push('\n');
        earlier.push_str(part);
    }
    let inherited = entry_points(&earlier);
    all.difference(&inherited).cloned().collect()
}

#[test]
fn every_entry_point_is_in_the_catalogue_once() {
    let mut listed: BTreeMap<&str, BTreeSet<String>> = BTreeMap::new();
    for i in catalogue() {
        let fresh = listed
            .entry(i.spec.shader.name)
            .or_default()
            .insert(i.spec.entry.to_string());
        assert!(fresh, "{} listed twice", i.spec.entry);
    }
    for shader in shaders() {
        assert_eq!(
            listed[shader.name],
            own_entry_points(shader),
            "{}: entry points against the catalogue",
            shader.name
        );
    }
}

fn check_interface(i: &Interface, precision: Precision) {
    let what = format!("{}::{} ({precision:?})", i.spec.shader.name, i.spec.entry);
    let (module, info) = parse(i.spec.shader.name, &i.spec.shader.text(precision));
    let index = module
        .entry_points
        .iter()
        .position(|e| e.name == i.spec.entry)
        .unwrap_or_else(|| panic!("{what}: no such entry point"));
    let uses = info.get_entry_point(index);
    let mut params = None;
    let mut used: BTreeMap<u32, Access> = BTreeMap::new();
    for (handle, var) in module.global_variables.iter() {
        let Some(binding) = &var.binding else {
            continue;
        };
        if uses[handle].is_empty() {
            continue;
        }
        assert_eq!(binding.group, 0, "{what}: every binding is in group 0");
        let access = match var.space {
            naga::AddressSpace::Uniform => Access::Uniform,
            naga::AddressSpace::Storage { access } => {
                if access.contains(naga::StorageAccess::STORE) {
                    Access::ReadWrite
                } else {
                    Access::Read
                }
            }
            other => panic!("{what}: binding {} in {other:?}", binding.binding),
        };
        if binding.binding == 0 {
            assert_eq!(
                access,
                Access::Uniform,
                "{what}: binding 0 is the params uniform"
            );
            params = Some(var.ty);
        } else {
            used.insert(binding.binding, access);
        }
    }
    let params = params.unwrap_or_else(|| panic!("{what}: reads no params at binding 0"));
    assert_layout(&what, &i.params, &module, params);
    let rust: BTreeMap<u32, Access> = i.spec.bindings.iter().copied().collect();
    assert_eq!(
        rust.len(),
        i.spec.bindings.len(),
        "{what}: a binding listed twice"
    );
    assert_eq!(rust, used, "{what}: bindings and access, Rust against WGSL");
}

#[test]
fn params_structs_and_bindings_match_the_shaders() {
    let all = catalogue();
    assert!(all.len() >= 20, "the catalogue lists every kernel");
    for i in &all {
        for precision in PRECISIONS {
            check_interface(i, precision);
        }
    }
}

#[test]
fn the_frame_table_matches_its_wgsl_struct() {
    let shader = &thermalloc::gpu::kernels::preprocess::SHADER;
    let (module, _) = parse(shader.name, &shader.text(Precision::F32));
    let (ty, _) = module
        .types
        .iter()
        .find(|(_, t)| t.name.as_deref() == Some("FrameInfo"))
        .expect("preprocess.wgsl declares FrameInfo");
    let rust = ParamsLayout {
        wgsl_name: "FrameInfo",
        size: std::mem::size_of::<FrameInfo>(),
        fields: vec![
            ("width", std::mem::offset_of!(FrameInfo, width)),
            ("height", std::mem::offset_of!(FrameInfo, height)),
            ("offset", std::mem::offset_of!(FrameInfo, offset)),
            ("sixteen_bit", std::mem::offset_of!(FrameInfo, sixteen_bit)),
        ],
    };
    assert_layout("preprocess frames", &rust, &module, ty);
}

/// The check itself can fail: a struct with a field moved, or a binding with the wrong access,
/// is caught.
#[test]
fn a_drifted_struct_or_binding_is_caught() {
    let good = catalogue()
        .into_iter()
        .find(|i| i.spec.entry == "layernorm")
        .unwrap();
    let mut swapped = good.params.clone();
    swapped.fields.swap(0, 1);
    let moved = Interface {
        spec: good.spec.clone(),
        params: swapped,
    };
    assert!(std::panic::catch_unwind(|| check_interface(&moved, Precision::F32)).is_err());
    let mut spec = good.spec.clone();
    spec.bindings = &[
        (1, Access::Read),
        (2, Access::Read),
        (3, Access::Read),
        (4, Access::Read),
    ];
    let wrong = Interface {
        spec,
        params: good.params.clone(),
    };
    assert!(std::panic::catch_unwind(|| check_interface(&wrong, Precision::F32)).is_err());
}
