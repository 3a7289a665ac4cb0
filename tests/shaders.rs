//! Every WGSL module parses and validates with naga, and each kernel's Rust side matches its
//! shader (reflected with naga, no GPU needed): the params struct has the WGSL struct's size,
//! field names and offsets, and the bindings Rust binds are the ones the entry point uses, with
//! the same access. Each module is checked in both precisions (`real` as f32 and as f16).

use std::collections::{BTreeMap, BTreeSet};
use thermalloc_gpu::kernels::preprocess::FrameInfo;
use thermalloc_gpu::kernels::{catalogue, shaders, Interface, ParamsLayout};
use thermalloc_gpu::spec::Access;
use thermalloc_gpu::Precision;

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
fn every_shader_file_is_part_of_a_module_that_validates() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("crates/gpu/shaders");
    let parts: Vec<&str> = shaders()
        .iter()
        .flat_map(|s| s.parts.iter().copied())
        .collect();
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(
            text == thermalloc_gpu::spec::COMMON || parts.contains(&text.as_str()),
            "{} is in no module the kernels compile",
            path.display()
        );
    }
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

/// Every entry point some module defines is run from some module (a module that shares a file
/// with another, such as the GEMM that reads A through a texture, runs only some of them), and
/// none is listed twice for one module.
#[test]
fn every_entry_point_is_in_the_catalogue_once() {
    let mut listed: BTreeSet<(&str, &str)> = BTreeSet::new();
    for i in catalogue() {
        let fresh = listed.insert((i.spec.shader.name, i.spec.entry));
        assert!(
            fresh,
            "{}::{} listed twice",
            i.spec.shader.name, i.spec.entry
        );
    }
    let run: BTreeSet<String> = listed.iter().map(|(_, e)| e.to_string()).collect();
    let defined: BTreeSet<String> = (shaders().iter())
        .flat_map(|s| entry_points(&s.text(Precision::F32)))
        .collect();
    assert_eq!(run, defined, "entry points against the catalogue");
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
            // The 2-D float textures the pipeline's layout declares, and nothing else.
            naga::AddressSpace::Handle => match module.types[var.ty].inner {
                naga::TypeInner::Image {
                    dim: naga::ImageDimension::D2,
                    arrayed: false,
                    class:
                        naga::ImageClass::Sampled {
                            kind: naga::ScalarKind::Float,
                            multi: false,
                        },
                } => Access::Texels,
                naga::TypeInner::Image {
                    dim: naga::ImageDimension::D2,
                    arrayed: false,
                    class:
                        naga::ImageClass::Storage {
                            format: naga::StorageFormat::Rgba32Float,
                            access: naga::StorageAccess::STORE,
                        },
                } => Access::TexelsOut,
                ref other => panic!("{what}: binding {} of {other:?}", binding.binding),
            },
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
    let shader = &thermalloc_gpu::kernels::preprocess::SHADER;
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
