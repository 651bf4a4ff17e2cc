//! ParaView output: XML unstructured grids (`.vtu`) made of 10-node
//! quadratic tetrahedra, and `.pvd` time-series collections.
//!
//! The `.vtu` files are written with `vtkio` in the XML format with inline
//! **binary (base64) encoded**, uncompressed, little-endian data arrays
//! (`header_type="UInt64"`); coordinates and data are `Float64`,
//! connectivity and offsets `UInt64`, cell types `UInt8`.

use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::Path;

use vtkio::model::{
    Attribute, Attributes, ByteOrder, CellType, Cells, DataSet, IOBuffer, UnstructuredGridPiece,
    Version, VertexNumbers, Vtk,
};

use super::{invalid_input, plain_io_error, write_atomically};

/// A field given at every mesh node (vertices and edge midpoints).
#[derive(Clone, Copy, Debug)]
pub enum PointData<'a> {
    /// One value per point.
    Scalar(&'a str, &'a [f64]),
    /// One 3-vector per point.
    Vector(&'a str, &'a [[f64; 3]]),
}

/// A field given per tetrahedron.
#[derive(Clone, Copy, Debug)]
pub enum CellData<'a> {
    /// One value per cell.
    Scalar(&'a str, &'a [f64]),
}

/// Six times the signed volume of the tetrahedron with vertices `t[0..4]`.
fn signed_volume6(points: &[[f64; 3]], t: &[usize; 10]) -> f64 {
    let [a, b, c, d] = [t[0], t[1], t[2], t[3]].map(|i| points[i]);
    let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
    let w = [d[0] - a[0], d[1] - a[1], d[2] - a[2]];
    u[0] * (v[1] * w[2] - v[2] * w[1]) - u[1] * (v[0] * w[2] - v[2] * w[0])
        + u[2] * (v[0] * w[1] - v[1] * w[0])
}

/// `t` in an order of positive volume: as it is, or with vertices 1 and 2 swapped (edge
/// (0,1) becomes (0,2), (1,3) becomes (2,3), and the other way round).
fn positive(points: &[[f64; 3]], t: &[usize; 10]) -> [usize; 10] {
    if signed_volume6(points, t) >= 0.0 {
        *t
    } else {
        [t[0], t[2], t[1], t[3], t[6], t[5], t[4], t[7], t[9], t[8]]
    }
}

/// Writes an XML unstructured grid of quadratic tetrahedra (VTK cell type 24,
/// `VTK_QUADRATIC_TETRA`).
///
/// Node order in each `tets10` entry is VTK's: the 4 vertices, then the
/// midpoints of edges (0,1), (1,2), (0,2), (0,3), (1,3), (2,3).
/// Every point-data array must have `points.len()` entries and every
/// cell-data array `tets10.len()` entries; node indices must be in range.
/// A tetrahedron whose vertices are ordered with negative volume is written
/// with vertices 1 and 2 (and their edges) swapped, so that every cell has the
/// positive volume VTK's filters (ParaView's Integrate Variables) assume.
/// The file is written whole (temporary file in the same directory, then
/// rename).
pub fn write_vtu(
    path: &Path,
    points: &[[f64; 3]],
    tets10: &[[usize; 10]],
    point_data: &[PointData],
    cell_data: &[CellData],
) -> io::Result<()> {
    let np = points.len();
    if let Some((i, t)) = tets10
        .iter()
        .enumerate()
        .find(|(_, t)| t.iter().any(|&n| n >= np))
    {
        return Err(invalid_input(format!(
            "write_vtu: tetrahedron {i} {t:?} refers to a node >= {np} points"
        )));
    }

    let mut attributes = Attributes::new();
    for pd in point_data {
        let attr = match *pd {
            PointData::Scalar(name, values) => {
                check_len("point", name, values.len(), np)?;
                Attribute::scalars(name, 1).with_data(IOBuffer::F64(values.to_vec()))
            }
            PointData::Vector(name, values) => {
                check_len("point", name, values.len(), np)?;
                Attribute::vectors(name)
                    .with_data(IOBuffer::F64(values.iter().flatten().copied().collect()))
            }
        };
        attributes.point.push(attr);
    }
    for cd in cell_data {
        let attr = match *cd {
            CellData::Scalar(name, values) => {
                check_len("cell", name, values.len(), tets10.len())?;
                Attribute::scalars(name, 1).with_data(IOBuffer::F64(values.to_vec()))
            }
        };
        attributes.cell.push(attr);
    }

    let piece = UnstructuredGridPiece {
        points: IOBuffer::F64(points.iter().flatten().copied().collect()),
        cells: Cells {
            cell_verts: VertexNumbers::XML {
                connectivity: tets10
                    .iter()
                    .flat_map(|t| positive(points, t))
                    .map(|n| n as u64)
                    .collect(),
                offsets: (1..=tets10.len() as u64).map(|i| 10 * i).collect(),
            },
            types: vec![CellType::QuadraticTetra; tets10.len()],
        },
        data: attributes,
    };
    let vtk = Vtk {
        version: Version::new((1, 0)),
        title: String::new(),
        byte_order: ByteOrder::LittleEndian,
        data: DataSet::inline(piece),
        file_path: None,
    };

    write_atomically(path, false, |tmp| {
        let mut w = BufWriter::new(File::create(tmp)?);
        vtk.write_xml(&mut w)
            .map_err(|e| plain_io_error(&e, "writing the VTK file"))?;
        w.flush()?;
        w.into_inner().map_err(|e| e.into_error())?.sync_all()
    })
}

fn check_len(kind: &str, name: &str, got: usize, want: usize) -> io::Result<()> {
    if got == want {
        Ok(())
    } else {
        Err(invalid_input(format!(
            "write_vtu: {kind} data '{name}' has {got} entries, expected {want}"
        )))
    }
}

/// Writes a ParaView collection (`.pvd`) listing a time series: one
/// `<DataSet timestep=".." file=".."/>` per entry, in the given order.
/// File names are written as given (normally relative to the `.pvd` file's
/// directory). Times must be finite. Written whole (temporary file, then
/// rename).
pub fn write_pvd(path: &Path, entries: &[(f64, String)]) -> io::Result<()> {
    let mut xml = String::from(
        "<?xml version=\"1.0\"?>\n\
         <VTKFile type=\"Collection\" version=\"0.1\" byte_order=\"LittleEndian\">\n  \
         <Collection>\n",
    );
    for (time, file) in entries {
        if !time.is_finite() {
            return Err(invalid_input(format!(
                "write_pvd: time {time} of '{file}' is not finite"
            )));
        }
        xml.push_str(&format!(
            "    <DataSet timestep=\"{}\" group=\"\" part=\"0\" file=\"{}\"/>\n",
            time,
            xml_escape(file)
        ));
    }
    xml.push_str("  </Collection>\n</VTKFile>\n");
    write_atomically(path, false, |tmp| {
        let mut f = File::create(tmp)?;
        f.write_all(xml.as_bytes())?;
        f.sync_all()
    })
}

fn xml_escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            c => out.push(c),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;
    use vtkio::model::{DataArray, Piece};

    fn test_dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("depsim-vtu-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    /// Two quadratic tetrahedra sharing the face (1,2,3), with midpoints.
    fn two_tets() -> (Vec<[f64; 3]>, Vec<[usize; 10]>) {
        let mut pts: Vec<[f64; 3]> = vec![
            [0.0, 0.0, 0.0],
            [1e-3, 0.0, 0.0],
            [0.0, 1e-3, 0.0],
            [0.0, 0.0, 1e-3],
            [1e-3, 1e-3, 1e-3 / 3.0],
        ];
        let mut mid = std::collections::HashMap::new();
        let mut tets = Vec::new();
        for v in [[0usize, 1, 2, 3], [1, 4, 2, 3]] {
            let mut t = [0usize; 10];
            t[..4].copy_from_slice(&v);
            for (k, (a, b)) in [(0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3)]
                .into_iter()
                .enumerate()
            {
                let key = (v[a].min(v[b]), v[a].max(v[b]));
                let idx = *mid.entry(key).or_insert_with(|| {
                    let (p, q) = (pts[v[a]], pts[v[b]]);
                    pts.push([
                        0.5 * (p[0] + q[0]),
                        0.5 * (p[1] + q[1]),
                        0.5 * (p[2] + q[2]),
                    ]);
                    pts.len() - 1
                });
                t[4 + k] = idx;
            }
            tets.push(t);
        }
        (pts, tets)
    }

    fn f64s(buf: &IOBuffer) -> Vec<f64> {
        match buf {
            IOBuffer::F64(v) => v.clone(),
            other => panic!("expected Float64 data, got {:?}", other.scalar_type()),
        }
    }

    fn find<'a>(attrs: &'a [Attribute], name: &str) -> &'a DataArray {
        attrs
            .iter()
            .find_map(|a| match a {
                Attribute::DataArray(d) if d.name == name => Some(d),
                _ => None,
            })
            .unwrap_or_else(|| panic!("array '{name}' missing"))
    }

    #[test]
    fn vtu_round_trip() {
        let dir = test_dir("roundtrip");
        let path = dir.join("mesh.vtu");
        let (pts, tets) = two_tets();
        let phi: Vec<f64> = pts
            .iter()
            .map(|p| 518.0 * (p[0] - 0.3 * p[2]) / 1e-3)
            .collect();
        let e: Vec<[f64; 3]> = pts
            .iter()
            .map(|p| [-5.18e5, 1.0 / 3.0, p[1] * 1e9 + 0.1])
            .collect();
        let eps = [1.0, 2.5];
        let vol = [1.0 / 6e9, 1e-10 / 7.0];
        write_vtu(
            &path,
            &pts,
            &tets,
            &[
                PointData::Scalar("potential", &phi),
                PointData::Vector("E", &e),
            ],
            &[
                CellData::Scalar("permittivity", &eps),
                CellData::Scalar("volume", &vol),
            ],
        )
        .unwrap();

        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains("format=\"binary\""), "expected base64 arrays");
        assert!(text.contains("type=\"UnstructuredGrid\""));
        assert!(text.contains("header_type=\"UInt64\""));
        assert!(text.contains("byte_order=\"LittleEndian\""));
        // no temporary file left behind
        let left: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(left, vec![std::ffi::OsString::from("mesh.vtu")]);

        let vtk = Vtk::import(&path).unwrap();
        let DataSet::UnstructuredGrid { pieces, .. } = vtk.data else {
            panic!("not an unstructured grid");
        };
        assert_eq!(pieces.len(), 1);
        let Piece::Inline(piece) = &pieces[0] else {
            panic!("piece not inline");
        };
        let flat: Vec<f64> = pts.iter().flatten().copied().collect();
        assert_eq!(f64s(&piece.points), flat);
        match &piece.cells.cell_verts {
            VertexNumbers::XML {
                connectivity,
                offsets,
            } => {
                let want: Vec<u64> = tets.iter().flatten().map(|&n| n as u64).collect();
                assert_eq!(connectivity, &want);
                assert_eq!(offsets, &vec![10, 20]);
            }
            other => panic!("unexpected vertex numbers {other:?}"),
        }
        assert_eq!(piece.cells.types, vec![CellType::QuadraticTetra; 2]);
        assert_eq!(CellType::QuadraticTetra as u8, 24);

        let p = &piece.data.point;
        assert_eq!(p.len(), 2);
        let a = find(p, "potential");
        assert_eq!(a.num_comp(), 1);
        assert_eq!(f64s(&a.data), phi);
        let a = find(p, "E");
        assert_eq!(a.num_comp(), 3);
        assert_eq!(
            f64s(&a.data),
            e.iter().flatten().copied().collect::<Vec<_>>()
        );
        let c = &piece.data.cell;
        assert_eq!(c.len(), 2);
        assert_eq!(f64s(&find(c, "permittivity").data), eps);
        assert_eq!(f64s(&find(c, "volume").data), vol);

        // Overwriting works and replaces the file whole.
        write_vtu(&path, &pts, &tets[..1], &[], &[]).unwrap();
        let vtk = Vtk::import(&path).unwrap();
        let DataSet::UnstructuredGrid { pieces, .. } = vtk.data else {
            panic!()
        };
        let Piece::Inline(piece) = &pieces[0] else {
            panic!()
        };
        assert_eq!(piece.cells.types.len(), 1);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn vtu_rejects_bad_input() {
        let dir = test_dir("bad");
        let path = dir.join("bad.vtu");
        let (pts, mut tets) = two_tets();
        let short = vec![0.0; pts.len() - 1];
        let err = write_vtu(&path, &pts, &tets, &[PointData::Scalar("s", &short)], &[]);
        assert_eq!(err.unwrap_err().kind(), io::ErrorKind::InvalidInput);
        let err = write_vtu(&path, &pts, &tets, &[], &[CellData::Scalar("c", &[1.0])]);
        assert_eq!(err.unwrap_err().kind(), io::ErrorKind::InvalidInput);
        tets[1][9] = pts.len();
        let err = write_vtu(&path, &pts, &tets, &[], &[]);
        assert_eq!(err.unwrap_err().kind(), io::ErrorKind::InvalidInput);
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A minimal XML well-formedness check: balanced tags, quoted
    /// attributes. Returns the (tag, attributes) of every start tag.
    fn parse_xml(s: &str) -> Vec<(String, Vec<(String, String)>)> {
        let mut stack: Vec<String> = Vec::new();
        let mut tags = Vec::new();
        let mut rest = s.trim_start();
        if let Some(r) = rest.strip_prefix("<?xml") {
            rest = &r[r.find("?>").expect("unterminated declaration") + 2..];
        }
        let mut seen_root = false;
        loop {
            let lt = match rest.find('<') {
                Some(i) => i,
                None => {
                    assert!(rest.trim().is_empty(), "text outside root");
                    break;
                }
            };
            assert!(
                !rest[..lt].contains('>') && !rest[..lt].contains('&') || !stack.is_empty(),
                "stray text"
            );
            let gt = rest[lt..].find('>').expect("unterminated tag") + lt;
            let tag = &rest[lt + 1..gt];
            rest = &rest[gt + 1..];
            if let Some(name) = tag.strip_prefix('/') {
                assert_eq!(stack.pop().as_deref(), Some(name.trim()), "unbalanced tags");
                continue;
            }
            assert!(
                !stack.is_empty() || !seen_root,
                "more than one root element"
            );
            seen_root = true;
            let self_closing = tag.ends_with('/');
            let body = tag.trim_end_matches('/');
            let (name, mut attrs_s) =
                body.split_at(body.find(char::is_whitespace).unwrap_or(body.len()));
            let mut attrs = Vec::new();
            loop {
                attrs_s = attrs_s.trim_start();
                if attrs_s.is_empty() {
                    break;
                }
                let eq = attrs_s.find('=').expect("attribute without value");
                let key = attrs_s[..eq].trim().to_string();
                let v = attrs_s[eq + 1..].trim_start();
                assert!(v.starts_with('"'), "unquoted attribute {key}");
                let end = v[1..].find('"').expect("unterminated attribute") + 1;
                let value = &v[1..end];
                assert!(!value.contains('<'));
                attrs.push((key, value.replace("&amp;", "&").replace("&quot;", "\"")));
                attrs_s = &v[end + 1..];
            }
            tags.push((name.to_string(), attrs));
            if !self_closing {
                stack.push(name.to_string());
            }
        }
        assert!(stack.is_empty(), "unclosed tags {stack:?}");
        tags
    }

    #[test]
    fn pvd_is_valid_xml_naming_the_files() {
        let dir = test_dir("pvd");
        let path = dir.join("series.pvd");
        let entries: Vec<(f64, String)> = vec![
            (0.0, "field_0000.vtu".into()),
            (1.5e-3, "field_0001.vtu".into()),
            (3.0e-3, "odd & \"name\".vtu".into()),
        ];
        write_pvd(&path, &entries).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let tags = parse_xml(&text);
        assert_eq!(tags[0].0, "VTKFile");
        assert!(tags[0].1.contains(&("type".into(), "Collection".into())));
        assert_eq!(tags[1].0, "Collection");
        let sets: Vec<_> = tags.iter().filter(|t| t.0 == "DataSet").collect();
        assert_eq!(sets.len(), entries.len());
        for (set, (t, f)) in sets.iter().zip(&entries) {
            let get = |k: &str| set.1.iter().find(|a| a.0 == k).unwrap().1.clone();
            assert_eq!(get("timestep").parse::<f64>().unwrap(), *t);
            assert_eq!(&get("file"), f);
        }
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
        assert!(write_pvd(&path, &[(f64::NAN, "x.vtu".into())]).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// The cells of a depsim mesh as written: every one of positive volume, each midpoint
    /// node the midpoint of its edge in VTK's order, the volumes summing to the box and the
    /// P2 quadrature of x^2 over the written cells giving the exact Lx^3 Ly Lz / 3 (what
    /// ParaView's Integrate Variables computes from the file). Half of the mesh's own
    /// tetrahedra (the reflected cells of the J1 split) have negative orientation, so
    /// without the reordering every check but the last fails.
    #[test]
    fn written_cells_have_positive_volume_and_integrate_exactly() {
        let size = [1e-3, 0.5e-3, 1e-3];
        let mesh = crate::mesh::Mesh::uniform(size, [4, 2, 4]);
        let pts = mesh.p2_points();
        let tets = mesh.all_tets();
        let negative = tets
            .iter()
            .filter(|t| signed_volume6(&pts, t) < 0.0)
            .count();
        assert!(negative > 0, "the mesh has negatively ordered tetrahedra");
        let dir = test_dir("orientation");
        let path = dir.join("mesh.vtu");
        write_vtu(&path, &pts, &tets, &[], &[]).unwrap();
        let vtk = Vtk::import(&path).unwrap();
        let DataSet::UnstructuredGrid { pieces, .. } = vtk.data else {
            panic!("not an unstructured grid");
        };
        let Piece::Inline(piece) = &pieces[0] else {
            panic!("piece not inline");
        };
        let xs = f64s(&piece.points);
        let p: Vec<[f64; 3]> = xs.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
        let VertexNumbers::XML { connectivity, .. } = &piece.cells.cell_verts else {
            panic!("not XML vertex numbers");
        };
        let (mut volume, mut integral) = (0.0, 0.0);
        for c in connectivity.chunks(10) {
            let t: [usize; 10] = std::array::from_fn(|k| c[k] as usize);
            let v = signed_volume6(&p, &t) / 6.0;
            assert!(v > 0.0, "cell {t:?} has volume {v}");
            for (k, (a, b)) in [(0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3)]
                .into_iter()
                .enumerate()
            {
                for x in 0..3 {
                    let mid = 0.5 * (p[t[a]][x] + p[t[b]][x]);
                    assert!((p[t[4 + k]][x] - mid).abs() < 1e-15, "edge {k} of {t:?}");
                }
            }
            volume += v;
            let f = |i: usize| p[t[i]][0] * p[t[i]][0];
            integral +=
                v * ((0..4).map(f).sum::<f64>() * -0.05 + (4..10).map(f).sum::<f64>() * 0.2);
        }
        let box_volume = size[0] * size[1] * size[2];
        assert!((volume - box_volume).abs() < 1e-12 * box_volume);
        let exact = size[0].powi(3) / 3.0 * size[1] * size[2];
        assert!(
            (integral - exact).abs() < 1e-12 * exact,
            "{integral} {exact}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
