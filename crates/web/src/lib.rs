//! The engine in a browser tab, on the browser's WebGPU (or the CPU reference), nothing
//! uploaded: `await Engine.load(weightsBytes)`, `await engine.infer(frames)`, `engine.info()`.
//! `web/` is the page built on it (`bash web/build.sh`).
//!
//! A frame is PNG, TIFF or FLIR bytes (`Uint8Array` or `ArrayBuffer`, told apart by their
//! signature, as the command line does), an `ImageData` of a grayscale picture, or
//! `{data: Uint16Array | Uint8Array, width, height}` of raw pixels, row-major.

use js_sys::{Array, ArrayBuffer, Reflect, Uint16Array, Uint8Array, Uint8ClampedArray};
use std::cell::RefCell;
use std::path::Path;
use std::rc::Rc;
use thermalloc::data::frame::{check_budget, MAX_FRAME_SIDE};
use thermalloc::data::{flir, Posed};
use thermalloc::{Backend, EngineOptions, Frame, FrameFile, FrameRef, Model, Pose};
use wasm_bindgen::prelude::*;
use wasm_bindgen::JsCast;

/// What `Engine.load` may be told; every field optional.
#[derive(serde::Deserialize, Default)]
#[serde(default, rename_all = "camelCase", deny_unknown_fields)]
struct LoadOptions {
    /// "gpu" (the default: the browser's WebGPU) or "cpu" (the f64 reference, slow).
    backend: Option<String>,
    max_batch: Option<usize>,
    max_pixels: Option<usize>,
    /// Kernel variants forced by name, as the command line's `THERMALLOC_GEMM`, … do.
    variants: Variants,
}

/// `{gemm, depthwise, attention, conv, mbconv, policy}`, each a name or absent.
#[derive(serde::Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
struct Variants {
    gemm: Option<String>,
    depthwise: Option<String>,
    attention: Option<String>,
    conv: Option<String>,
    mbconv: Option<String>,
    policy: Option<String>,
}

/// What `engine.info()` says.
#[derive(serde::Serialize)]
#[serde(rename_all = "camelCase")]
struct Info<'a> {
    version: &'a str,
    backend: &'a str,
    device: String,
    precision: &'a str,
    capacity: usize,
    max_pixels: usize,
    config: &'a thermalloc::Config,
    /// "family/variant" of each op, in graph order (empty on the CPU).
    kernels: Vec<String>,
}

/// A model loaded onto a device.
#[wasm_bindgen]
pub struct Engine {
    /// Shared with the inference a promise is running, which holds it until it settles.
    inner: Rc<RefCell<thermalloc::Engine>>,
}

#[wasm_bindgen]
impl Engine {
    /// `await Engine.load(weights, {backend, maxBatch, maxPixels})`: `weights` is a
    /// safetensors file's bytes (`Uint8Array`), checked as the command line checks a file.
    pub async fn load(weights: Vec<u8>, options: JsValue) -> Result<Engine, JsError> {
        let asked: LoadOptions = match options.is_undefined() || options.is_null() {
            true => LoadOptions::default(),
            false => serde_wasm_bindgen::from_value(options)
                .map_err(|e| JsError::new(&format!("Engine.load options: {e}")))?,
        };
        let mut options = EngineOptions::default();
        if let Some(backend) = &asked.backend {
            options.backend = backend.parse().map_err(|e: String| JsError::new(&e))?;
        }
        if let Some(batch) = asked.max_batch {
            options.max_batch = batch;
        }
        if let Some(pixels) = asked.max_pixels {
            options.max_pixels = pixels;
        }
        let v = asked.variants;
        options.variants = thermalloc::VariantOverrides {
            gemm: v.gemm,
            depthwise: v.depthwise,
            attention: v.attention,
            conv: v.conv,
            mbconv: v.mbconv,
            policy: v.policy,
        };
        let model = Model::from_bytes(Path::new("weights"), weights).map_err(js_error)?;
        let engine = thermalloc::Engine::from_model_async(model, &options)
            .await
            .map_err(js_error)?;
        Ok(Engine {
            inner: Rc::new(RefCell::new(engine)),
        })
    }

    /// `await engine.infer(frames)`: an array of frames in, their [`Poses`] out, in order.
    #[expect(
        clippy::await_holding_refcell_ref,
        reason = "the borrow is the engine's lock while it runs: every other use try_borrows \
                  and answers an error, not a panic"
    )]
    pub fn infer(&self, frames: Array) -> js_sys::Promise {
        let engine = self.inner.clone();
        wasm_bindgen_futures::future_to_promise(async move {
            let mut engine = engine.try_borrow_mut().map_err(|_| {
                JsError::new("this engine is already running an inference: await it first")
            })?;
            let max_pixels = engine.max_pixels();
            let frames = (frames.iter().enumerate())
                .map(|(i, f)| frame_of(&f, i, max_pixels))
                .collect::<Result<Vec<Frame>, JsError>>()?;
            let poses = engine.infer_async(&frames).await.map_err(js_error)?;
            Ok(Poses { poses }.into())
        })
    }

    /// `{version, backend, device, precision, capacity, maxPixels, config}`.
    pub fn info(&self) -> Result<JsValue, JsError> {
        let engine = self.inner.try_borrow().map_err(|_| {
            JsError::new("this engine is running an inference: ask once it is done")
        })?;
        let info = Info {
            version: thermalloc::VERSION,
            backend: match engine.backend() {
                Backend::Gpu => "gpu",
                Backend::Cpu => "cpu",
            },
            device: engine.device_name(),
            precision: engine.precision().name(),
            capacity: engine.capacity(),
            max_pixels: engine.max_pixels(),
            config: &engine.model().config,
            kernels: (engine.variants().into_iter())
                .map(|(_, family, variant)| format!("{family}/{variant}"))
                .collect(),
        };
        let to_object = serde_wasm_bindgen::Serializer::json_compatible();
        serde::Serialize::serialize(&info, &to_object).map_err(|e| JsError::new(&e.to_string()))
    }
}

/// `await shaderErrors(precision)`: what this browser's shader compiler rejects of every
/// pipeline the engine can compile ("module entry: message" each), in "f32" (the default) or
/// "f16"; empty where it takes them all.
#[wasm_bindgen(js_name = shaderErrors)]
pub async fn shader_errors(precision: Option<String>) -> Result<Vec<String>, JsError> {
    let mut options = EngineOptions::default();
    if let Some(name) = precision {
        options.precision = name.parse().map_err(|e: String| JsError::new(&e))?;
    }
    thermalloc::shader_compiler_errors(&options)
        .await
        .map_err(js_error)
}

/// `framesOf(bytes, name)`: a file's frames for `engine.infer`, each `{name, bytes}` and named
/// as the command line names it: a FLIR recording (`.seq`, `.csq`, `.fff`) its frames in order
/// as `rec.seq#0`, `rec.seq#1`, … (views of `bytes`, not copies), any other file itself.
#[wasm_bindgen(js_name = framesOf)]
pub fn frames_of(bytes: Uint8Array, name: String) -> Result<Array, JsError> {
    let path = Path::new(&name);
    let frames = Array::new();
    let push = |name: &str, bytes: Uint8Array| -> Result<(), JsError> {
        let frame = js_sys::Object::new();
        Reflect::set(&frame, &"name".into(), &name.into())
            .and_then(|_| Reflect::set(&frame, &"bytes".into(), &bytes))
            .map_err(|_| JsError::new("framesOf: cannot build a frame object"))?;
        frames.push(&frame);
        Ok(())
    };
    if !flir::is_flir_file(path) {
        push(&name, bytes)?;
        return Ok(frames);
    }
    let ranges = flir::frame_ranges_in(&bytes.to_vec(), path).map_err(js_error)?;
    for (index, range) in ranges.into_iter().enumerate() {
        let view = bytes.subarray(range.start as u32, range.end as u32);
        push(&format!("{name}#{index}"), view)?;
    }
    Ok(frames)
}

/// `isFrameFile(name)`: whether the command line reads a file of this name as frames (what a
/// folder's files are filtered by).
#[wasm_bindgen(js_name = isFrameFile)]
pub fn is_frame_file(name: &str) -> bool {
    thermalloc::data::frame::is_frame_file(Path::new(name))
}

/// The poses of one inference, in the order of its frames.
#[wasm_bindgen]
#[derive(Default)]
pub struct Poses {
    poses: Vec<Pose>,
}

#[wasm_bindgen]
impl Poses {
    /// No poses yet: `extend` gathers those of several inferences (a page's batches).
    #[wasm_bindgen(constructor)]
    pub fn new() -> Poses {
        Poses::default()
    }

    /// `other`'s poses after these.
    pub fn extend(&mut self, other: &Poses) {
        self.poses.extend_from_slice(&other.poses);
    }

    #[wasm_bindgen(getter)]
    pub fn length(&self) -> usize {
        self.poses.len()
    }

    /// Frame `i`'s pose as `[x, y, z, qw, qx, qy, qz]`.
    pub fn get(&self, i: usize) -> Result<Vec<f32>, JsError> {
        match self.poses.get(i) {
            Some(pose) => Ok(pose.to_array().to_vec()),
            None => Err(JsError::new(&format!(
                "pose {i} of {}: past the last",
                self.poses.len()
            ))),
        }
    }

    /// The command line's CSV (`frame,x,y,z,qw,qx,qy,qz`), frame `i` named `names[i]`.
    pub fn csv(&self, names: Vec<String>) -> Result<String, JsError> {
        self.written(names, |posed| posed.csv())
    }

    /// A TUM trajectory, timed as the command line times it: a name that is a time in
    /// seconds (`1234.5.png`), else the frame's index.
    pub fn tum(&self, names: Vec<String>) -> Result<String, JsError> {
        self.written(names, |posed| posed.tum())
    }
}

impl Poses {
    /// The command line's pose writer on frames named `names`, one for each pose.
    fn written(&self, names: Vec<String>, write: fn(&Posed) -> String) -> Result<String, JsError> {
        if names.len() != self.poses.len() {
            return Err(JsError::new(&format!(
                "{} names for {} poses: one each",
                names.len(),
                self.poses.len()
            )));
        }
        let frames: Vec<FrameRef> = names.iter().map(|n| FrameRef::file(Path::new(n))).collect();
        let poses: Vec<Option<Pose>> = self.poses.iter().copied().map(Some).collect();
        Ok(write(&Posed::new(&frames, &poses).map_err(js_error)?))
    }
}

fn js_error(e: thermalloc::Error) -> JsError {
    JsError::new(&e.to_string())
}

/// Frame `i` of an inference, from any of the kinds the module's doc lists.
fn frame_of(value: &JsValue, i: usize, max_pixels: usize) -> Result<Frame, JsError> {
    let name = format!("frames[{i}]");
    let origin = Path::new(&name);
    let bytes = match (
        value.dyn_ref::<Uint8Array>(),
        value.dyn_ref::<ArrayBuffer>(),
    ) {
        (Some(bytes), _) => Some(bytes.to_vec()),
        (None, Some(buffer)) => Some(Uint8Array::new(buffer).to_vec()),
        (None, None) => None,
    };
    if let Some(bytes) = bytes {
        return Frame::decode_within(&bytes, origin, max_pixels).map_err(js_error);
    }
    let kinds = "a frame is PNG/TIFF/FLIR bytes (Uint8Array or ArrayBuffer), an ImageData, or \
                 {data: Uint16Array | Uint8Array, width, height}";
    if !value.is_object() {
        return Err(JsError::new(&format!("{name}: {kinds}")));
    }
    let field = |key: &str| Reflect::get(value, &JsValue::from_str(key)).unwrap_or_default();
    let side = |key: &str| -> Result<usize, JsError> {
        match field(key).as_f64() {
            Some(v) if v.fract() == 0.0 && (1.0..=MAX_FRAME_SIDE as f64).contains(&v) => {
                Ok(v as usize)
            }
            _ => Err(JsError::new(&format!(
                "{name}.{key}: expected a whole number of pixels, 1 to {MAX_FRAME_SIDE}"
            ))),
        }
    };
    let (width, height) = (side("width")?, side("height")?);
    check_budget(origin, width, height, max_pixels).map_err(js_error)?;
    let data = field("data");
    let frame = if let Some(rgba) = data.dyn_ref::<Uint8ClampedArray>() {
        gray_of_image_data(&rgba.to_vec(), width, height).map_err(|msg| {
            JsError::new(&format!("{name}: an ImageData of {width}×{height}: {msg}"))
        })?
    } else if let Some(words) = data.dyn_ref::<Uint16Array>() {
        Frame::from_u16(width, height, words.to_vec())
    } else if let Some(bytes) = data.dyn_ref::<Uint8Array>() {
        Frame::from_u8(width, height, bytes.to_vec())
    } else {
        return Err(JsError::new(&format!("{name}.data: {kinds}")));
    };
    frame.map_err(|e| JsError::new(&format!("{name}: {e}")))
}

/// An `ImageData`'s pixels as an 8-bit frame: a grayscale picture drawn on a canvas has equal
/// red, green and blue, and anything else is refused, as a colour PNG is.
fn gray_of_image_data(
    rgba: &[u8],
    width: usize,
    height: usize,
) -> Result<thermalloc::Result<Frame>, String> {
    if rgba.len() != width * height * 4 {
        return Err(format!(
            "{} bytes of RGBA, expected {}",
            rgba.len(),
            width * height * 4
        ));
    }
    let mut gray = Vec::with_capacity(width * height);
    for (at, px) in rgba.chunks_exact(4).enumerate() {
        if px[0] != px[1] || px[1] != px[2] {
            return Err(format!(
                "pixel ({}, {}) is in colour (red {}, green {}, blue {}): a thermal frame is \
                 grayscale",
                at % width,
                at / width,
                px[0],
                px[1],
                px[2]
            ));
        }
        gray.push(px[0]);
    }
    Ok(Frame::from_u8(width, height, gray))
}
