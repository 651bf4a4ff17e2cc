//! The checkpoint file of `depsim run` (`checkpoint.bin` in the output folder): a JSON header
//! and named arrays of raw little-endian f64, so every floating-point number comes back with
//! the bits it had (a decimal round trip through JSON is not guaranteed to, and cannot hold
//! the infinities a run's statistics start from).
//!
//! Layout: the line `depsim-checkpoint 1`, the header's length in bytes as a little-endian
//! u64, the header (JSON: [`Header`], which lists the arrays' names and lengths), then the
//! arrays in that order. What a run puts in it is the business of `depsim run` (the depsim-cli crate); this module only
//! reads and writes the container, and refuses anything that is not one whole.
//!
//! Every array has a fixed place in the file, so that several writers can fill one file (MPI
//! ranks, each its rows: [`Checkpoint::push_elsewhere`], [`Checkpoint::write_held`],
//! [`write_values_at`]) and a reader can take only the rows it needs: [`Checkpoint::read`]
//! reads the header, checks the file's length against it, and reads an array when it is
//! first asked for ([`Checkpoint::array`]) or a range of it without keeping it
//! ([`Checkpoint::rows`]).

use serde::{Deserialize, Serialize};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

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

/// Where an array's values are.
#[derive(Clone, Debug, PartialEq)]
enum Slot {
    /// In memory.
    Held(Vec<f64>),
    /// In the file the checkpoint was read from, read on first use.
    InFile(OnceLock<Result<Vec<f64>, String>>),
    /// Written into the file by other writers ([`Checkpoint::push_elsewhere`]).
    Elsewhere,
}

/// A checkpoint: its header, and its arrays in memory or in the file it was read from.
#[derive(Clone, Debug)]
pub struct Checkpoint {
    /// The integers and strings.
    pub header: Header,
    arrays: Vec<Slot>,
    /// The file [`Checkpoint::read`] opened, held open (a run that writes its next
    /// checkpoint over the path, by a rename, leaves this one readable), and where its
    /// arrays start: after the header as written, whose bytes another serialisation of the
    /// parsed header need not reproduce.
    source: Option<(PathBuf, Arc<std::fs::File>, u64)>,
}

impl PartialEq for Checkpoint {
    fn eq(&self, other: &Checkpoint) -> bool {
        self.header == other.header
            && self.arrays == other.arrays
            && self.source.as_ref().map(|s| &s.0) == other.source.as_ref().map(|s| &s.0)
    }
}

impl Checkpoint {
    /// A checkpoint with `header` (its `arrays` list is filled in by [`Checkpoint::push`]).
    pub fn new(mut header: Header) -> Checkpoint {
        header.arrays.clear();
        Checkpoint {
            header,
            arrays: Vec::new(),
            source: None,
        }
    }

    /// Appends the array `name`.
    pub fn push(&mut self, name: &str, values: Vec<f64>) {
        debug_assert!(self.header.arrays.iter().all(|(n, _)| n != name));
        self.header.arrays.push((name.to_string(), values.len()));
        self.arrays.push(Slot::Held(values));
    }

    /// Appends the array `name` of `len` values that other writers put into the file
    /// ([`Checkpoint::offset`], [`write_values_at`]); [`Checkpoint::write_held`] leaves its
    /// place to them.
    pub fn push_elsewhere(&mut self, name: &str, len: usize) {
        debug_assert!(self.header.arrays.iter().all(|(n, _)| n != name));
        self.header.arrays.push((name.to_string(), len));
        self.arrays.push(Slot::Elsewhere);
    }

    /// The header's bytes and the byte offset of every array in the file this checkpoint
    /// writes, in order, and the file's length.
    fn layout(&self) -> (Vec<u8>, Vec<u64>, u64) {
        let header = serde_json::to_vec(&self.header).expect("a header serialises");
        let mut at = (MAGIC.len() + 8 + header.len()) as u64;
        let mut offsets = Vec::with_capacity(self.header.arrays.len());
        for (_, n) in &self.header.arrays {
            offsets.push(at);
            at += 8 * *n as u64;
        }
        (header, offsets, at)
    }

    /// The byte offset of the array `name` in the file.
    pub fn offset(&self, name: &str) -> Option<u64> {
        let i = self.index(name)?;
        Some(self.layout().1[i])
    }

    fn index(&self, name: &str) -> Option<usize> {
        self.header.arrays.iter().position(|(n, _)| n == name)
    }

    /// Writes the file's length, the header and the arrays held here into `file`, leaving
    /// the places of the arrays pushed with [`Checkpoint::push_elsewhere`] to their writers.
    pub fn write_held(&self, file: &std::fs::File) -> std::io::Result<()> {
        let (header, offsets, len) = self.layout();
        file.set_len(len)?;
        let mut head = Vec::with_capacity(MAGIC.len() + 8 + header.len());
        head.extend_from_slice(MAGIC);
        head.extend_from_slice(&(header.len() as u64).to_le_bytes());
        head.extend_from_slice(&header);
        file.write_all_at(&head, 0)?;
        for (i, slot) in self.arrays.iter().enumerate() {
            if let Slot::Held(a) = slot {
                write_values_at(file, offsets[i], a)?;
            }
        }
        Ok(())
    }

    /// Whether the checkpoint has the array `name`.
    pub fn has(&self, name: &str) -> bool {
        self.index(name).is_some()
    }

    /// The length of the array `name`, if the checkpoint has it (without reading it).
    pub fn array_len(&self, name: &str) -> Option<usize> {
        self.index(name).map(|i| self.header.arrays[i].1)
    }

    /// The array `name`, which must have `len` values (`None`: any length); read from the
    /// file on first use.
    pub fn array(&self, name: &str, len: Option<usize>) -> Result<&[f64], String> {
        let i = self
            .index(name)
            .ok_or_else(|| format!("the checkpoint has no array \"{name}\""))?;
        let a: &[f64] = match &self.arrays[i] {
            Slot::Held(a) => a,
            Slot::InFile(cell) => cell
                .get_or_init(|| self.read_range(i, 0, self.header.arrays[i].1))
                .as_ref()
                .map_err(|e| e.clone())?,
            Slot::Elsewhere => {
                return Err(format!("the array \"{name}\" is written by other writers"))
            }
        };
        match len {
            Some(l) if a.len() != l => Err(format!(
                "the checkpoint's array \"{name}\" has {} values, expected {l} (another mesh or particle count?)",
                a.len()
            )),
            _ => Ok(a),
        }
    }

    /// Values `start .. start + count` of the array `name` (read from the file without
    /// keeping the array if it is not in memory).
    pub fn rows(&self, name: &str, start: usize, count: usize) -> Result<Vec<f64>, String> {
        let i = self
            .index(name)
            .ok_or_else(|| format!("the checkpoint has no array \"{name}\""))?;
        let n = self.header.arrays[i].1;
        if start.checked_add(count).is_none_or(|e| e > n) {
            return Err(format!(
                "values {start}..{} of the array \"{name}\", which has {n}",
                start.saturating_add(count)
            ));
        }
        match &self.arrays[i] {
            Slot::Held(a) => Ok(a[start..start + count].to_vec()),
            Slot::InFile(cell) => match cell.get() {
                Some(Ok(a)) => Ok(a[start..start + count].to_vec()),
                _ => self.read_range(i, start, count),
            },
            Slot::Elsewhere => Err(format!("the array \"{name}\" is written by other writers")),
        }
    }

    /// Values `start .. start + count` of array `i` from the source file.
    fn read_range(&self, i: usize, start: usize, count: usize) -> Result<Vec<f64>, String> {
        let (_, file, data) = self.source.as_ref().ok_or("no file to read from")?;
        let name = &self.header.arrays[i].0;
        let before: u64 = self.header.arrays[..i].iter().map(|a| a.1 as u64).sum();
        let at = data + 8 * (before + start as u64);
        let mut bytes = vec![0u8; 8 * count];
        file.read_exact_at(&mut bytes, at)
            .map_err(|e| format!("reading the array \"{name}\": {e}"))?;
        Ok(bytes
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect())
    }

    /// The whole file's bytes (every array held here).
    pub fn to_bytes(&self) -> Vec<u8> {
        let (header, _, len) = self.layout();
        let mut out = Vec::with_capacity(len as usize);
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&(header.len() as u64).to_le_bytes());
        out.extend_from_slice(&header);
        for i in 0..self.arrays.len() {
            let a = self
                .array(&self.header.arrays[i].0, None)
                .expect("every array at hand");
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
        Ok(Checkpoint {
            header,
            arrays: arrays.into_iter().map(Slot::Held).collect(),
            source: None,
        })
    }

    /// Reads the header of `path` and checks the file's length against it; the arrays are
    /// read when asked for. The error says what is wrong with the file.
    pub fn read(path: &Path) -> Result<Checkpoint, String> {
        let f = std::fs::File::open(path).map_err(|e| e.to_string())?;
        let size = f.metadata().map_err(|e| e.to_string())?.len();
        let mut magic = vec![0u8; MAGIC.len() + 8];
        f.read_exact_at(&mut magic, 0)
            .map_err(|_| "not a depsim checkpoint (version 1), or truncated before the header")?;
        let (m, len) = magic.split_at(MAGIC.len());
        if m != MAGIC {
            return Err("not a depsim checkpoint (version 1)".into());
        }
        let len = u64::from_le_bytes(len.try_into().expect("8 bytes"));
        if size < (MAGIC.len() + 8) as u64 + len {
            return Err("truncated in the header".into());
        }
        let mut head = vec![0u8; len as usize];
        f.read_exact_at(&mut head, (MAGIC.len() + 8) as u64)
            .map_err(|e| format!("reading the header: {e}"))?;
        let header: Header =
            serde_json::from_slice(&head).map_err(|e| format!("the header does not parse: {e}"))?;
        let c = Checkpoint {
            arrays: header
                .arrays
                .iter()
                .map(|_| Slot::InFile(OnceLock::new()))
                .collect(),
            header,
            source: Some((
                path.to_path_buf(),
                Arc::new(f),
                (MAGIC.len() + 8) as u64 + len,
            )),
        };
        let mut offsets = Vec::with_capacity(c.header.arrays.len());
        let mut want = (MAGIC.len() + 8) as u64 + len;
        for (_, n) in &c.header.arrays {
            offsets.push(want);
            want += 8 * *n as u64;
        }
        if size < want {
            let i = offsets.iter().rposition(|&o| o <= size).unwrap_or(0);
            return Err(format!(
                "truncated in the array \"{}\"",
                c.header.arrays.get(i).map_or("", |a| a.0.as_str())
            ));
        }
        if size > want {
            return Err(format!(
                "{} bytes after the last array (damaged?)",
                size - want
            ));
        }
        Ok(c)
    }
}

/// Writes `values` as little-endian f64 into `file` from byte `offset` on (one writer's part
/// of an array: its place [`Checkpoint::offset`] plus 8 bytes a value before it).
pub fn write_values_at(file: &std::fs::File, offset: u64, values: &[f64]) -> std::io::Result<()> {
    let mut bytes = Vec::with_capacity(8 * values.len());
    for v in values {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    file.write_all_at(&bytes, offset)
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

    /// A file read back (lazily) has every bit, whole arrays and ranges; the same cuts,
    /// padding and foreign bytes as above are refused when it is read.
    #[test]
    fn a_file_read_lazily_keeps_every_bit_and_is_refused_when_not_whole() {
        let dir = std::env::temp_dir().join(format!("depsim-ckpt-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("c.bin");
        let c = sample();
        let b = c.to_bytes();
        std::fs::write(&path, &b).unwrap();
        let back = Checkpoint::read(&path).unwrap();
        assert_eq!(back.header, c.header);
        let bits = |a: &[f64]| a.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(
            bits(&back.rows("u", 1, 3).unwrap()),
            bits(&c.array("u", None).unwrap()[1..4])
        );
        assert!(back.rows("u", 3, 3).unwrap_err().contains("which has 5"));
        for (name, n) in [("u", 5), ("empty", 0), ("p", 1)] {
            assert_eq!(
                bits(back.array(name, Some(n)).unwrap()),
                bits(c.array(name, None).unwrap())
            );
        }
        assert_eq!(back.to_bytes(), b);
        for cut in [0, 5, MAGIC.len() + 4, MAGIC.len() + 20, b.len() - 1] {
            std::fs::write(&path, &b[..cut]).unwrap();
            assert!(Checkpoint::read(&path).is_err(), "cut at {cut}");
        }
        let mut longer = b.clone();
        longer.push(0);
        std::fs::write(&path, &longer).unwrap();
        assert!(Checkpoint::read(&path)
            .unwrap_err()
            .contains("after the last array"));
        std::fs::write(&path, b"t,id,x\n").unwrap();
        assert!(Checkpoint::read(&path).is_err());
        // A header whose bytes another serialisation does not reproduce (spaces here; a
        // float parsed to a neighbour in practice): the arrays start where the file says.
        let header = serde_json::to_vec_pretty(&c.header).unwrap();
        let mut spaced = MAGIC.to_vec();
        spaced.extend_from_slice(&(header.len() as u64).to_le_bytes());
        spaced.extend_from_slice(&header);
        spaced.extend_from_slice(&b[b.len() - 8 * 6..]);
        std::fs::write(&path, &spaced).unwrap();
        let back = Checkpoint::read(&path).unwrap();
        assert_eq!(
            bits(back.array("p", Some(1)).unwrap()),
            bits(c.array("p", None).unwrap())
        );
        assert_eq!(
            bits(&back.rows("u", 0, 5).unwrap()),
            bits(c.array("u", None).unwrap())
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Arrays written by other writers into their places, the rest by the checkpoint: the
    /// file is the one a single writer makes.
    #[test]
    fn arrays_written_elsewhere_make_the_single_writers_file() {
        let dir = std::env::temp_dir().join(format!("depsim-ckpt-w-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("c.bin");
        let whole = sample();
        let u = whole.array("u", None).unwrap().to_vec();
        let mut c = Checkpoint::new(whole.header.clone());
        c.push_elsewhere("u", 5);
        c.push("empty", Vec::new());
        c.push("p", vec![std::f64::consts::PI]);
        assert!(c.array("u", None).unwrap_err().contains("other writers"));
        let f = std::fs::File::create(&path).unwrap();
        c.write_held(&f).unwrap();
        let at = c.offset("u").unwrap();
        write_values_at(&f, at + 8 * 3, &u[3..]).unwrap();
        write_values_at(&f, at, &u[..3]).unwrap();
        drop(f);
        assert_eq!(std::fs::read(&path).unwrap(), whole.to_bytes());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
