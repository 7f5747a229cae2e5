//! PCD (Point Cloud Library format), versions 0.5–0.7: ascii, binary and
//! binary_compressed (LZF), organized clouds with NaNs.

use std::io::{Read, Write};

use super::error::{Located, Position, ReadProblem, ReadResult, header, truncated, value};
use super::source::{Scalar, Source, parse_f32};
use super::{CloudBuilder, Encoding, for_each_record};
use crate::cloud::PointCloud;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Data {
    Ascii,
    Binary,
    Compressed,
}

#[derive(Debug)]
struct Field {
    name: String,
    ty: Scalar,
    count: usize,
}

impl Field {
    fn bytes(&self) -> usize {
        self.ty.size() * self.count
    }
}

struct Header {
    origin: Option<[f64; 3]>,
    fields: Vec<Field>,
    width: u64,
    height: u64,
    points: u64,
    data: Data,
}

/// LZF expands at most 264 bytes out of a 3-byte back reference.
const LZF_MAX_RATIO: u64 = 88;

fn pcd_type(ty: &str, size: usize, position: Position) -> ReadResult<Scalar> {
    let scalar = match (ty, size) {
        ("I", 1) => Scalar::I8,
        ("U", 1) => Scalar::U8,
        ("I", 2) => Scalar::I16,
        ("U", 2) => Scalar::U16,
        ("I", 4) => Scalar::I32,
        ("U", 4) => Scalar::U32,
        ("I", 8) => Scalar::I64,
        ("U", 8) => Scalar::U64,
        ("F", 4) => Scalar::F32,
        ("F", 8) => Scalar::F64,
        _ => {
            return Err(Located::at(
                position,
                ReadProblem::UnsupportedType(format!("PCD field TYPE {ty} with SIZE {size}")),
            ));
        }
    };
    Ok(scalar)
}

fn read_header<R: Read>(src: &mut Source<R>) -> ReadResult<Header> {
    let mut line = String::new();
    let mut names: Option<Vec<String>> = None;
    let mut sizes: Option<(Vec<usize>, Position)> = None;
    let mut types: Option<(Vec<String>, Position)> = None;
    let mut counts: Option<Vec<usize>> = None;
    let mut width = None;
    let mut height = None;
    let mut points = None;
    let mut origin = None;
    loop {
        if !src.read_line(&mut line)? {
            return Err(truncated(src.line(), "header has no DATA line"));
        }
        let trimmed = line.trim();
        if let Some(comment) = trimmed.strip_prefix('#') {
            if let Some(o) = super::parse_origin_comment(comment) {
                origin = Some(o);
            }
            continue;
        }
        if trimmed.is_empty() {
            continue;
        }
        let mut words = trimmed.split_whitespace();
        let key = words.next().unwrap_or("").to_ascii_uppercase();
        let rest: Vec<&str> = words.collect();
        let at = src.line();
        let numbers = |what: &str| -> ReadResult<Vec<usize>> {
            rest.iter()
                .map(|w| {
                    w.parse::<usize>().map_err(|_| {
                        header(at, format!("{what} value {w:?} is not a whole number"))
                    })
                })
                .collect()
        };
        let one = |what: &str| -> ReadResult<u64> {
            match rest.as_slice() {
                [w] => w
                    .parse::<u64>()
                    .map_err(|_| header(at, format!("{what} {w:?} is not a whole number"))),
                _ => Err(header(at, format!("{what} needs exactly one value"))),
            }
        };
        match key.as_str() {
            "VERSION" | "VIEWPOINT" => {}
            "FIELDS" | "COLUMNS" => names = Some(rest.iter().map(|s| (*s).to_string()).collect()),
            "SIZE" => sizes = Some((numbers("SIZE")?, at)),
            "TYPE" => types = Some((rest.iter().map(|s| s.to_ascii_uppercase()).collect(), at)),
            "COUNT" => counts = Some(numbers("COUNT")?),
            "WIDTH" => width = Some(one("WIDTH")?),
            "HEIGHT" => height = Some(one("HEIGHT")?),
            "POINTS" => points = Some(one("POINTS")?),
            "DATA" => {
                let data = match rest.first().map(|s| s.to_ascii_lowercase()).as_deref() {
                    Some("ascii") => Data::Ascii,
                    Some("binary") => Data::Binary,
                    Some("binary_compressed") => Data::Compressed,
                    other => {
                        return Err(header(
                            at,
                            format!("unknown DATA type {:?}", other.unwrap_or("")),
                        ));
                    }
                };
                let names = names.ok_or_else(|| header(at, "no FIELDS line before DATA"))?;
                let (sizes, size_at) =
                    sizes.ok_or_else(|| header(at, "no SIZE line before DATA"))?;
                let (types, type_at) =
                    types.ok_or_else(|| header(at, "no TYPE line before DATA"))?;
                let counts = counts.unwrap_or_else(|| vec![1; names.len()]);
                if sizes.len() != names.len() {
                    return Err(header(
                        size_at,
                        format!(
                            "SIZE has {} entries for {} FIELDS",
                            sizes.len(),
                            names.len()
                        ),
                    ));
                }
                if types.len() != names.len() {
                    return Err(header(
                        type_at,
                        format!(
                            "TYPE has {} entries for {} FIELDS",
                            types.len(),
                            names.len()
                        ),
                    ));
                }
                if counts.len() != names.len() {
                    return Err(header(
                        at,
                        format!(
                            "COUNT has {} entries for {} FIELDS",
                            counts.len(),
                            names.len()
                        ),
                    ));
                }
                let mut fields = Vec::with_capacity(names.len());
                for (((name, size), ty), count) in
                    names.into_iter().zip(sizes).zip(types).zip(counts)
                {
                    if count == 0 || count > 1 << 16 {
                        return Err(header(
                            at,
                            format!("COUNT {count} of field {name} is out of range"),
                        ));
                    }
                    fields.push(Field {
                        name,
                        ty: pcd_type(&ty, size, type_at)?,
                        count,
                    });
                }
                let width = width.ok_or_else(|| header(at, "no WIDTH line before DATA"))?;
                let height = height.unwrap_or(1);
                let declared = width
                    .checked_mul(height)
                    .ok_or_else(|| header(at, "WIDTH x HEIGHT overflows"))?;
                let points = points.unwrap_or(declared);
                if points != declared {
                    return Err(header(
                        at,
                        format!("POINTS {points} differs from WIDTH x HEIGHT = {width} x {height}"),
                    ));
                }
                return Ok(Header {
                    origin,
                    fields,
                    width,
                    height,
                    points,
                    data,
                });
            }
            other => return Err(header(at, format!("unknown header keyword {other:?}"))),
        }
    }
}

/// Where the kept fields start within a record (row layout) and their types.
struct FieldMap {
    xyz: [(usize, Scalar); 3],
    normal: Option<[(usize, Scalar); 3]>,
    intensity: Option<(usize, Scalar)>,
    /// Index of each kept field in `fields`, for the column layout.
    xyz_fields: [usize; 3],
    normal_fields: Option<[usize; 3]>,
    intensity_field: Option<usize>,
}

fn field_map(fields: &[Field], at: Position) -> ReadResult<FieldMap> {
    let find = |name: &str| {
        fields
            .iter()
            .position(|f| f.name.eq_ignore_ascii_case(name))
    };
    let mut offsets = Vec::with_capacity(fields.len());
    let mut offset = 0;
    for f in fields {
        offsets.push(offset);
        offset += f.bytes();
    }
    let slot = |i: usize| (offsets[i], fields[i].ty);
    let (Some(x), Some(y), Some(z)) = (find("x"), find("y"), find("z")) else {
        return Err(Located::at(
            at,
            ReadProblem::NoCoordinates("FIELDS lacks x, y or z".into()),
        ));
    };
    let normal_fields = match (find("normal_x"), find("normal_y"), find("normal_z")) {
        (Some(a), Some(b), Some(c)) => Some([a, b, c]),
        _ => None,
    };
    let intensity_field = find("intensity");
    Ok(FieldMap {
        xyz: [slot(x), slot(y), slot(z)],
        normal: normal_fields.map(|n| [slot(n[0]), slot(n[1]), slot(n[2])]),
        intensity: intensity_field.map(slot),
        xyz_fields: [x, y, z],
        normal_fields,
        intensity_field,
    })
}

pub(crate) fn read<R: Read>(
    src: &mut Source<R>,
    builder: &mut CloudBuilder,
) -> ReadResult<Option<(u64, u64)>> {
    let info = read_header(src)?;
    let at = src.line();
    let map = field_map(&info.fields, at)?;
    if let Some(origin) = info.origin {
        builder.set_origin(origin);
    }
    let organized = (info.height > 1).then_some((info.width, info.height));
    let stride: usize = info.fields.iter().map(Field::bytes).sum();
    match info.data {
        Data::Ascii => read_ascii(src, builder, &info, &map)?,
        Data::Binary => {
            let needed = info.points.saturating_mul(stride as u64);
            if needed > src.remaining() {
                return Err(truncated(
                    src.byte(),
                    format!(
                        "header declares {} points of {stride} bytes ({needed} bytes) but only {} bytes follow",
                        info.points,
                        src.remaining()
                    ),
                ));
            }
            prepare(builder, &map, info.points, src.byte())?;
            let all_f32 = map.xyz.iter().all(|(_, t)| *t == Scalar::F32);
            for_each_record(src, info.points, stride, "point data", |record| {
                push_row(builder, &map, all_f32, record);
            })?;
        }
        Data::Compressed => read_compressed(src, builder, &info, &map, stride)?,
    }
    Ok(organized)
}

fn prepare(
    builder: &mut CloudBuilder,
    map: &FieldMap,
    points: u64,
    at: Position,
) -> ReadResult<()> {
    builder.prepare(
        map.normal.is_some(),
        map.intensity.is_some(),
        usize::try_from(points).unwrap_or(usize::MAX),
        at,
    )
}

#[inline]
fn push_row(builder: &mut CloudBuilder, map: &FieldMap, all_f32: bool, record: &[u8]) {
    let get32 = |(offset, ty): (usize, Scalar)| ty.decode_f32(&record[offset..], false);
    let get = |(offset, ty): (usize, Scalar)| ty.decode(&record[offset..], false);
    let normal = map
        .normal
        .map_or([0.0; 3], |n| [get32(n[0]), get32(n[1]), get32(n[2])]);
    let intensity = map.intensity.map_or(0.0, get32);
    if all_f32 {
        builder.push_f32(
            [get32(map.xyz[0]), get32(map.xyz[1]), get32(map.xyz[2])],
            normal,
            intensity,
        );
    } else {
        builder.push_f64(
            [get(map.xyz[0]), get(map.xyz[1]), get(map.xyz[2])],
            normal,
            intensity,
        );
    }
}

fn read_compressed<R: Read>(
    src: &mut Source<R>,
    builder: &mut CloudBuilder,
    info: &Header,
    map: &FieldMap,
    stride: usize,
) -> ReadResult<()> {
    let sizes_at = src.byte();
    let mut sizes = [0u8; 8];
    src.read_exact(&mut sizes, "compressed block sizes")?;
    let compressed_len = u64::from(u32::from_le_bytes([sizes[0], sizes[1], sizes[2], sizes[3]]));
    let raw_len = u64::from(u32::from_le_bytes([sizes[4], sizes[5], sizes[6], sizes[7]]));
    let expected = info.points.saturating_mul(stride as u64);
    if raw_len != expected {
        return Err(value(
            sizes_at,
            format!(
                "uncompressed size {raw_len} differs from {} points x {stride} bytes = {expected}",
                info.points
            ),
        ));
    }
    if compressed_len > src.remaining() {
        return Err(truncated(
            src.byte(),
            format!(
                "compressed block of {compressed_len} bytes but only {} bytes follow",
                src.remaining()
            ),
        ));
    }
    if raw_len > compressed_len.saturating_mul(LZF_MAX_RATIO) + 8 {
        return Err(Located::at(
            sizes_at,
            ReadProblem::Compressed(format!(
                "{compressed_len} compressed bytes cannot hold {raw_len} bytes"
            )),
        ));
    }
    if raw_len == 0 {
        prepare(builder, map, 0, sizes_at)?;
        return Ok(());
    }
    let data_at = src.byte();
    let mut compressed = vec![0u8; usize::try_from(compressed_len).unwrap_or(0)];
    src.read_exact(&mut compressed, "compressed block")?;
    let raw_len_usize = usize::try_from(raw_len).unwrap_or(0);
    let raw = lzf::decompress(&compressed, raw_len_usize)
        .map_err(|e| Located::at(data_at, ReadProblem::Compressed(e.to_string())))?;
    drop(compressed);
    if raw.len() != raw_len_usize {
        return Err(Located::at(
            data_at,
            ReadProblem::Compressed(format!(
                "decompressed to {} bytes, expected {raw_len}",
                raw.len()
            )),
        ));
    }
    // Column layout: all points' values of field 0, then of field 1, ...
    let n = raw_len_usize / stride.max(1);
    let mut column_start = Vec::with_capacity(info.fields.len());
    let mut start = 0usize;
    for f in &info.fields {
        column_start.push(start);
        start += f.bytes() * n;
    }
    let column = |field: usize, point: usize| -> &[u8] {
        let f = &info.fields[field];
        let begin = column_start[field] + point * f.bytes();
        &raw[begin..begin + f.ty.size()]
    };
    prepare(builder, map, info.points, data_at)?;
    let types = |i: usize| info.fields[i].ty;
    let all_f32 = map.xyz_fields.iter().all(|&i| types(i) == Scalar::F32);
    for point in 0..n {
        let get32 = |i: usize| types(i).decode_f32(column(i, point), false);
        let normal = map
            .normal_fields
            .map_or([0.0; 3], |f| [get32(f[0]), get32(f[1]), get32(f[2])]);
        let intensity = map.intensity_field.map_or(0.0, get32);
        let [x, y, z] = map.xyz_fields;
        if all_f32 {
            builder.push_f32([get32(x), get32(y), get32(z)], normal, intensity);
        } else {
            let get = |i: usize| types(i).decode(column(i, point), false);
            builder.push_f64([get(x), get(y), get(z)], normal, intensity);
        }
    }
    Ok(())
}

fn read_ascii<R: Read>(
    src: &mut Source<R>,
    builder: &mut CloudBuilder,
    info: &Header,
    map: &FieldMap,
) -> ReadResult<()> {
    let values_per_point: usize = info.fields.iter().map(|f| f.count).sum();
    let min_bytes = (2 * values_per_point).max(2) as u64;
    let capacity = info.points.min(src.remaining() / min_bytes);
    prepare(builder, map, capacity, src.line())?;
    // Index of the first value of each field within a line's tokens.
    let mut first_token = Vec::with_capacity(info.fields.len());
    let mut t = 0;
    for f in &info.fields {
        first_token.push(t);
        t += f.count;
    }
    let mut line = String::new();
    let mut read = 0u64;
    while read < info.points {
        if !src.read_line(&mut line)? {
            return Err(truncated(
                Position::Line(line_of(src.line()) + 1),
                format!(
                    "header declares {} points but the file ends after {read}",
                    info.points
                ),
            ));
        }
        if line.trim().is_empty() {
            continue;
        }
        let tokens: Vec<&str> = line.split_whitespace().collect();
        let at = src.line();
        if tokens.len() != values_per_point {
            return Err(value(
                at,
                format!(
                    "point {read} has {} values, FIELDS/COUNT expect {values_per_point}",
                    tokens.len()
                ),
            ));
        }
        let parse = |field: usize| -> ReadResult<(f64, f32)> {
            let token = tokens[first_token[field]];
            let ty = info.fields[field].ty;
            let v = ty.parse_text(token).ok_or_else(|| {
                value(
                    at,
                    format!(
                        "field {}: {token:?} is not a number",
                        info.fields[field].name
                    ),
                )
            })?;
            #[allow(clippy::cast_possible_truncation)]
            let v32 = if ty.is_integer() {
                v as f32
            } else {
                parse_f32(token).unwrap_or(v as f32)
            };
            Ok((v, v32))
        };
        let [x, y, z] = map.xyz_fields;
        let (px, px32) = parse(x)?;
        let (py, py32) = parse(y)?;
        let (pz, pz32) = parse(z)?;
        let normal = match map.normal_fields {
            Some([a, b, c]) => [parse(a)?.1, parse(b)?.1, parse(c)?.1],
            None => [0.0; 3],
        };
        let intensity = match map.intensity_field {
            Some(i) => parse(i)?.1,
            None => 0.0,
        };
        super::ply::push_text_point(builder, [px, py, pz], [px32, py32, pz32], normal, intensity);
        read += 1;
    }
    Ok(())
}

fn line_of(p: Position) -> u64 {
    match p {
        Position::Line(l) => l,
        _ => 0,
    }
}

pub(crate) fn write(
    out: &mut impl Write,
    cloud: &PointCloud,
    encoding: Encoding,
) -> std::io::Result<()> {
    let wide = cloud.origin() != [0.0; 3];
    let coord_size = if wide { 8 } else { 4 };
    let mut names = vec!["x", "y", "z"];
    let mut sizes = vec![coord_size; 3];
    if cloud.normals().is_some() {
        names.extend(["normal_x", "normal_y", "normal_z"]);
        sizes.extend([4, 4, 4]);
    }
    if cloud.intensities().is_some() {
        names.push("intensity");
        sizes.push(4);
    }
    let data = match encoding {
        Encoding::Ascii => "ascii",
        Encoding::Binary | Encoding::BinaryBigEndian => "binary",
        Encoding::Compressed => "binary_compressed",
    };
    let join = |v: Vec<String>| v.join(" ");
    writeln!(
        out,
        "# .PCD v0.7 - Point Cloud Data file format (written by mobiscan)"
    )?;
    if let Some(comment) = super::origin_comment(cloud) {
        writeln!(out, "# {comment}")?;
    }
    writeln!(out, "VERSION 0.7")?;
    writeln!(out, "FIELDS {}", names.join(" "))?;
    writeln!(
        out,
        "SIZE {}",
        join(sizes.iter().map(ToString::to_string).collect())
    )?;
    writeln!(
        out,
        "TYPE {}",
        join(names.iter().map(|_| "F".to_string()).collect())
    )?;
    writeln!(
        out,
        "COUNT {}",
        join(names.iter().map(|_| "1".to_string()).collect())
    )?;
    writeln!(
        out,
        "WIDTH {}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {}",
        cloud.len(),
        cloud.len()
    )?;
    writeln!(out, "DATA {data}")?;
    match encoding {
        Encoding::Ascii => {
            for i in 0..cloud.len() {
                super::write_position_text(out, cloud, i)?;
                if let Some(n) = cloud.normals() {
                    write!(out, " {} {} {}", n[i][0], n[i][1], n[i][2])?;
                }
                if let Some(v) = cloud.intensities() {
                    write!(out, " {}", v[i])?;
                }
                writeln!(out)?;
            }
            Ok(())
        }
        Encoding::Binary | Encoding::BinaryBigEndian => {
            for i in 0..cloud.len() {
                write_coords(out, cloud, i, wide)?;
                if let Some(n) = cloud.normals() {
                    for c in n[i] {
                        out.write_all(&c.to_le_bytes())?;
                    }
                }
                if let Some(v) = cloud.intensities() {
                    out.write_all(&v[i].to_le_bytes())?;
                }
            }
            Ok(())
        }
        Encoding::Compressed => write_compressed(out, cloud, wide),
    }
}

fn write_coords(
    out: &mut impl Write,
    cloud: &PointCloud,
    i: usize,
    wide: bool,
) -> std::io::Result<()> {
    if wide {
        for c in cloud.point_in_frame(i) {
            out.write_all(&c.to_le_bytes())?;
        }
    } else {
        for c in cloud.positions()[i] {
            out.write_all(&c.to_le_bytes())?;
        }
    }
    Ok(())
}

fn write_compressed(out: &mut impl Write, cloud: &PointCloud, wide: bool) -> std::io::Result<()> {
    // Column layout, as PCL writes it: each field's values for all points.
    let n = cloud.len();
    let mut raw: Vec<u8> = Vec::new();
    for axis in 0..3 {
        if wide {
            raw.extend((0..n).flat_map(|i| cloud.point_in_frame(i)[axis].to_le_bytes()));
        } else {
            raw.extend(cloud.positions().iter().flat_map(|p| p[axis].to_le_bytes()));
        }
    }
    if let Some(normals) = cloud.normals() {
        for axis in 0..3 {
            raw.extend(normals.iter().flat_map(|p| p[axis].to_le_bytes()));
        }
    }
    if let Some(v) = cloud.intensities() {
        raw.extend(v.iter().flat_map(|x| x.to_le_bytes()));
    }
    let too_big = || std::io::Error::other("cloud too large for one PCD compressed block (4 GiB)");
    let raw_len = u32::try_from(raw.len()).map_err(|_| too_big())?;
    let compressed = if raw.is_empty() {
        Vec::new()
    } else {
        lzf::compress(&raw).unwrap_or_else(|_| literal_lzf(&raw))
    };
    let compressed_len = u32::try_from(compressed.len()).map_err(|_| too_big())?;
    out.write_all(&compressed_len.to_le_bytes())?;
    out.write_all(&raw_len.to_le_bytes())?;
    out.write_all(&compressed)
}

/// An LZF stream of literal runs only: valid for any input, used when the
/// data does not compress (LZF's encoder then refuses).
fn literal_lzf(raw: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(raw.len() + raw.len() / 32 + 1);
    for run in raw.chunks(32) {
        // A control byte below 32 announces `control + 1` literal bytes.
        #[allow(clippy::cast_possible_truncation)]
        out.push((run.len() - 1) as u8);
        out.extend_from_slice(run);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn literal_stream_decompresses_to_its_input() {
        let raw: Vec<u8> = (0..1000u32)
            .map(|i| (i.wrapping_mul(2_654_435_761u32) >> 24) as u8)
            .collect();
        let packed = literal_lzf(&raw);
        assert_eq!(lzf::decompress(&packed, raw.len()).unwrap(), raw);
    }
}
