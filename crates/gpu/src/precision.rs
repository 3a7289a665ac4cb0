//! The number format a graph stores its activations and weights in. Every kernel reads them as
//! `real` (`real4`), widens to f32, accumulates in f32 and narrows what it stores, so one WGSL
//! source gives both precisions: the module's first lines say what `real` is. Frames, the
//! preprocessing planes, uniform weights and the poses stay f32.

use half::f16;

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Precision {
    #[default]
    F32,
    /// Half the bytes moved; needs the adapter's `SHADER_F16`.
    F16,
}

impl std::str::FromStr for Precision {
    type Err = String;

    /// "f32" or "f16", as the command line, Python and the C ABI spell them.
    fn from_str(s: &str) -> Result<Precision, String> {
        match s {
            "f32" => Ok(Precision::F32),
            "f16" => Ok(Precision::F16),
            other => Err(format!("precision {other:?}: expected \"f32\" or \"f16\"")),
        }
    }
}

impl Precision {
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F16 => "f16",
        }
    }

    /// Bytes of one stored number.
    pub fn bytes(self) -> usize {
        match self {
            Precision::F32 => 4,
            Precision::F16 => 2,
        }
    }

    /// What a shader module starts with (an `enable` must come before any declaration).
    pub fn header(self) -> &'static str {
        match self {
            Precision::F32 => "alias real = f32;\nalias real4 = vec4<f32>;\n",
            Precision::F16 => "enable f16;\nalias real = f16;\nalias real4 = vec4<f16>;\n",
        }
    }

    /// The device feature a module of this precision needs.
    pub fn feature(self) -> wgpu::Features {
        match self {
            Precision::F32 => wgpu::Features::empty(),
            Precision::F16 => wgpu::Features::SHADER_F16,
        }
    }

    /// Numbers as this precision stores them, padded to a whole number of 4-byte words (the
    /// copy granularity).
    pub fn encode(self, data: &[f32]) -> Vec<u8> {
        let mut bytes: Vec<u8> = match self {
            Precision::F32 => bytemuck::cast_slice(data).to_vec(),
            Precision::F16 => data
                .iter()
                .flat_map(|&v| f16::from_f32(v).to_le_bytes())
                .collect(),
        };
        bytes.resize(bytes.len().next_multiple_of(4), 0);
        bytes
    }

    /// The first `count` numbers of `bytes`, widened to f32.
    pub fn decode(self, bytes: &[u8], count: usize) -> Vec<f32> {
        match self {
            Precision::F32 => bytemuck::cast_slice::<u8, f32>(&bytes[..4 * count]).to_vec(),
            Precision::F16 => bytes[..2 * count]
                .chunks_exact(2)
                .map(|b| f16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
        }
    }

    /// A number as this precision would store it.
    pub fn round(self, v: f32) -> f32 {
        match self {
            Precision::F32 => v,
            Precision::F16 => f16::from_f32(v).to_f32(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f16_round_trips_and_pads_to_words() {
        let data = [1.0, -0.5, 65504.0];
        let bytes = Precision::F16.encode(&data);
        assert_eq!(bytes.len(), 8);
        assert_eq!(Precision::F16.decode(&bytes, 3), data);
        assert_eq!(Precision::F16.round(1.0 + 1e-4), 1.0);
        assert_eq!(
            Precision::F32.decode(&Precision::F32.encode(&data), 3),
            data
        );
    }
}
