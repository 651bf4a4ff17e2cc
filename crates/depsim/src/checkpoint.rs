//! The checkpoint file of `depsim run` (`checkpoint.bin` in the output folder): a JSON header
//! and named arrays of raw little-endian f64, so every floating-point number comes back with
//! the bits it had (a decimal round trip through JSON is not guaranteed to, and cannot hold
//! the infinities a run's statistics start from).
//!
//! Layout: the line `depsim-checkpoint 1`, the header's length in bytes as a little-endian
//! u64, the header (JSON: [`Header`], which lists the arrays' names and lengths), then the
//! arrays in that order. What a run puts in it is the business of `depsim run` (the depsim-cli crate); this module only
//! reads and writes the container, and refuses anything that is not one whole.

use serde::{Deserialize, Serialize};
use std::path::Path;

/// The file name in a run's output folder.
pub const FILE: &str = "checkpoint.bin";

const MAGIC: &[u8] = b"depsim-checkpoint 1\n";

/// The integers and strings of a checkpoint (the floating-point data are in the arrays).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// The depsim version that wrote it.
    pub version: String,
    /// The scenario as its TOML text, and the name its output folder was derived from.
    pub scenario_toml: String,
    /// The name the output folder was derived from.
    pub scenario_name: String,
    /// The force model in effect (the scenario's, or `--force`).
    pub force: String,
    /// Steps done, and steps of the whole run.
    pub step: usize,
    /// Steps of the whole run.
    pub n_steps: usize,
    /// The run's own integer state and output so far (see `run::Progress`).
    pub run: serde_json::Value,
    /// Names and lengths of the arrays that follow the header, in order.
    pub arrays: Vec<(String, usize)>,
}

/// A checkpoint in memory.
#[derive(Clone, Debug, PartialEq)]
pub struct Checkpoint {
    /// The integers and strings.
    pub header: Header,
    arrays: Vec<Vec<f64>>,
}

impl Checkpoint {
    /// A checkpoint with `header` (its `arrays` list is filled in by [`Checkpoint::push`]).
    pub fn new(mut header: Header) -> Checkpoint {
        header.arrays.clear();
        Checkpoint {
            header,
            arrays: Vec::new(),
        }
    }

    /// Appends the array `name`.
    pub fn push(&mut self, name: &str, values: Vec<f64>) {
        debug_assert!(self.header.arrays.iter().all(|(n, _)| n != name));
        self.header.arrays.push((name.to_string(), values.len()));
        self.arrays.push(values);
    }

    /// Whether the checkpoint has the array `name`.
    pub fn has(&self, name: &str) -> bool {
        self.header.arrays.iter().any(|(n, _)| n == name)
    }

    /// The array `name`, which must have `len` values (`None`: any length).
    pub fn array(&self, name: &str, len: Option<usize>) -> Result<&[f64], String> {
        let i = self
            .header
            .arrays
            .iter()
            .position(|(n, _)| n == name)
            .ok_or_else(|| format!("the checkpoint has no array \"{name}\""))?;
        let a = &self.arrays[i];
        match len {
            Some(l) if a.len() != l => Err(format!(
                "the checkpoint's array \"{name}\" has {} values, expected {l} (another mesh or particle count?)",
                a.len()
            )),
            _ => Ok(a),
        }
    }

    /// The whole file's bytes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let header = serde_json::to_vec(&self.header).expect("a header serialises");
        let n: usize = self.arrays.iter().map(Vec::len).sum();
        let mut out = Vec::with_capacity(MAGIC.len() + 8 + header.len() + 8 * n);
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&(header.len() as u64).to_le_bytes());
        out.extend_from_slice(&header);
        for a in &self.arrays {
            for v in a {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        out
    }

    /// Parses a file's bytes; every length is checked, trailing bytes are an error.
    pub fn from_bytes(bytes: &[u8]) -> Result<Checkpoint, String> {
        let rest = bytes
            .strip_prefix(MAGIC)
            .ok_or("not a depsim checkpoint (version 1)")?;
        if rest.len() < 8 {
            return Err("truncated before the header".into());
        }
        let (len, rest) = rest.split_at(8);
        let len = u64::from_le_bytes(len.try_into().expect("8 bytes")) as usize;
        if rest.len() < len {
            return Err("truncated in the header".into());
        }
        let (head, mut data) = rest.split_at(len);
        let header: Header =
            serde_json::from_slice(head).map_err(|e| format!("the header does not parse: {e}"))?;
        let mut arrays = Vec::with_capacity(header.arrays.len());
        for (name, n) in &header.arrays {
            let bytes = n
                .checked_mul(8)
                .filter(|&b| b <= data.len())
                .ok_or_else(|| format!("truncated in the array \"{name}\""))?;
            let (a, r) = data.split_at(bytes);
            arrays.push(
                a.chunks_exact(8)
                    .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
                    .collect(),
            );
            data = r;
        }
        if !data.is_empty() {
            return Err(format!(
                "{} bytes after the last array (damaged?)",
                data.len()
            ));
        }
        Ok(Checkpoint { header, arrays })
    }

    /// Reads `path`; the error says what is wrong with it.
    pub fn read(path: &Path) -> Result<Checkpoint, String> {
        let bytes = std::fs::read(path).map_err(|e| e.to_string())?;
        Checkpoint::from_bytes(&bytes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Checkpoint {
        let mut c = Checkpoint::new(Header {
            version: "0.1.0".into(),
            scenario_toml: "[time]\ndt = 1e-4\n".into(),
            scenario_name: "s".into(),
            force: "mst".into(),
            step: 7,
            n_steps: 10,
            run: serde_json::json!({"csv": "t,id\n0,0\n"}),
            arrays: Vec::new(),
        });
        c.push(
            "u",
            vec![0.1, -0.0, f64::INFINITY, f64::MIN_POSITIVE / 3.0, 1e300],
        );
        c.push("empty", Vec::new());
        c.push("p", vec![std::f64::consts::PI]);
        c
    }

    #[test]
    fn round_trip_keeps_every_bit() {
        let c = sample();
        let back = Checkpoint::from_bytes(&c.to_bytes()).unwrap();
        assert_eq!(back.header, c.header);
        let bits = |a: &[f64]| a.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        for (name, n) in [("u", 5), ("empty", 0), ("p", 1)] {
            assert_eq!(
                bits(back.array(name, Some(n)).unwrap()),
                bits(c.array(name, None).unwrap())
            );
        }
        assert!(back
            .array("u", Some(4))
            .unwrap_err()
            .contains("has 5 values"));
        assert!(back.array("phi", None).unwrap_err().contains("no array"));
    }

    #[test]
    fn truncated_padded_or_foreign_files_are_refused() {
        let b = sample().to_bytes();
        for cut in [0, 5, MAGIC.len() + 4, MAGIC.len() + 20, b.len() - 1] {
            assert!(Checkpoint::from_bytes(&b[..cut]).is_err(), "cut at {cut}");
        }
        let mut longer = b.clone();
        longer.push(0);
        assert!(Checkpoint::from_bytes(&longer)
            .unwrap_err()
            .contains("after the last array"));
        assert!(Checkpoint::from_bytes(b"t,id,x\n").is_err());
    }
}
