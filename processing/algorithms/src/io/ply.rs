//! PLY (Stanford polygon format): ascii, binary little- and big-endian.
//!
//! Only the `vertex` element is kept (x, y, z; nx, ny, nz; intensity); other
//! properties and elements (faces, range grids) are skipped.

use std::io::{Read, Write};

use super::error::{Position, ReadResult, header, truncated, value};
use super::source::{Scalar, Source, parse_f32};
use super::{CloudBuilder, Encoding, for_each_record, write_position_text};
use crate::cloud::PointCloud;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Body {
    Ascii,
    LittleEndian,
    BigEndian,
}

#[derive(Debug, Clone, Copy)]
enum Kind {
    Scalar(Scalar),
    List { count: Scalar, item: Scalar },
}

#[derive(Debug)]
struct Property {
    name: String,
    kind: Kind,
}

#[derive(Debug)]
struct Element {
    name: String,
    count: u64,
    properties: Vec<Property>,
}

impl Element {
    /// The record size when every property is a scalar.
    fn fixed_stride(&self) -> Option<usize> {
        self.properties
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(s) => Some(s.size()),
                Kind::List { .. } => None,
            })
            .sum()
    }

    /// The fewest bytes one binary record can take.
    fn min_binary_size(&self) -> usize {
        self.properties
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(s) => s.size(),
                Kind::List { count, .. } => count.size(),
            })
            .sum()
    }

    fn find(&self, names: &[&str]) -> Option<usize> {
        self.properties
            .iter()
            .position(|p| names.iter().any(|n| p.name.eq_ignore_ascii_case(n)))
    }
}

fn scalar_type(name: &str) -> Option<Scalar> {
    Some(match name {
        "char" | "int8" => Scalar::I8,
        "uchar" | "uint8" => Scalar::U8,
        "short" | "int16" => Scalar::I16,
        "ushort" | "uint16" => Scalar::U16,
        "int" | "int32" => Scalar::I32,
        "uint" | "uint32" => Scalar::U32,
        "float" | "float32" => Scalar::F32,
        "double" | "float64" => Scalar::F64,
        _ => return None,
    })
}

struct Header {
    body: Body,
    elements: Vec<Element>,
    origin: Option<[f64; 3]>,
}

fn read_header<R: Read>(src: &mut Source<R>) -> ReadResult<Header> {
    let mut line = String::new();
    if !src.read_line(&mut line)? || line.trim() != "ply" {
        return Err(header(
            Position::Line(1),
            "not a PLY file (first line is not `ply`)",
        ));
    }
    let mut body = None;
    let mut elements: Vec<Element> = Vec::new();
    let mut origin = None;
    loop {
        if !src.read_line(&mut line)? {
            return Err(truncated(src.line(), "header has no `end_header`"));
        }
        let mut words = line.split_whitespace();
        match words.next() {
            Some("comment") => {
                if let Some(o) =
                    super::parse_origin_comment(line.trim_start().trim_start_matches("comment"))
                {
                    origin = Some(o);
                }
            }
            None | Some("obj_info") => {}
            Some("format") => {
                body = Some(match words.next() {
                    Some("ascii") => Body::Ascii,
                    Some("binary_little_endian") => Body::LittleEndian,
                    Some("binary_big_endian") => Body::BigEndian,
                    other => {
                        return Err(header(
                            src.line(),
                            format!("unknown format {:?}", other.unwrap_or("")),
                        ));
                    }
                });
            }
            Some("element") => {
                let (Some(name), Some(count)) = (words.next(), words.next()) else {
                    return Err(header(src.line(), "`element` needs a name and a count"));
                };
                let count = count.parse::<u64>().map_err(|_| {
                    header(
                        src.line(),
                        format!("element count {count:?} is not a whole number"),
                    )
                })?;
                elements.push(Element {
                    name: name.to_string(),
                    count,
                    properties: Vec::new(),
                });
            }
            Some("property") => {
                let position = src.line();
                let Some(element) = elements.last_mut() else {
                    return Err(header(position, "`property` before any `element`"));
                };
                let words: Vec<&str> = words.collect();
                let unknown = |t: &str| {
                    super::error::Located::at(
                        position,
                        super::ReadProblem::UnsupportedType(format!("PLY property type {t:?}")),
                    )
                };
                let property = match words.as_slice() {
                    ["list", count, item, name] => {
                        let count_type = scalar_type(count).ok_or_else(|| unknown(count))?;
                        if !count_type.is_integer() {
                            return Err(header(position, "list count type must be an integer"));
                        }
                        Property {
                            name: (*name).to_string(),
                            kind: Kind::List {
                                count: count_type,
                                item: scalar_type(item).ok_or_else(|| unknown(item))?,
                            },
                        }
                    }
                    [ty, name] => Property {
                        name: (*name).to_string(),
                        kind: Kind::Scalar(scalar_type(ty).ok_or_else(|| unknown(ty))?),
                    },
                    _ => return Err(header(position, "malformed `property` line")),
                };
                element.properties.push(property);
            }
            Some("end_header") => break,
            Some(other) => {
                return Err(header(
                    src.line(),
                    format!("unknown header keyword {other:?}"),
                ));
            }
        }
    }
    let body = body.ok_or_else(|| header(src.line(), "no `format` line"))?;
    Ok(Header {
        body,
        elements,
        origin,
    })
}

/// Where the kept vertex properties are.
struct VertexMap {
    xyz: [usize; 3],
    normal: Option<[usize; 3]>,
    intensity: Option<usize>,
    xyz_f32: bool,
}

fn vertex_map(element: &Element, position: Position) -> ReadResult<VertexMap> {
    let scalar_at = |i: usize| match element.properties[i].kind {
        Kind::Scalar(s) => Ok(s),
        Kind::List { .. } => Err(header(
            position,
            format!("vertex property {} is a list", element.properties[i].name),
        )),
    };
    let (Some(x), Some(y), Some(z)) = (
        element.find(&["x"]),
        element.find(&["y"]),
        element.find(&["z"]),
    ) else {
        return Err(super::error::Located::at(
            position,
            super::ReadProblem::NoCoordinates("vertex element lacks x, y or z".into()),
        ));
    };
    let xyz = [x, y, z];
    let mut xyz_f32 = true;
    for &i in &xyz {
        xyz_f32 &= scalar_at(i)? == Scalar::F32;
    }
    let normal = match (
        element.find(&["nx", "normal_x"]),
        element.find(&["ny", "normal_y"]),
        element.find(&["nz", "normal_z"]),
    ) {
        (Some(a), Some(b), Some(c)) => {
            for i in [a, b, c] {
                scalar_at(i)?;
            }
            Some([a, b, c])
        }
        _ => None,
    };
    let intensity = element.find(&["intensity", "scalar_intensity"]);
    if let Some(i) = intensity {
        scalar_at(i)?;
    }
    Ok(VertexMap {
        xyz,
        normal,
        intensity,
        xyz_f32,
    })
}

pub(crate) fn read<R: Read>(
    src: &mut Source<R>,
    builder: &mut CloudBuilder,
) -> ReadResult<Option<(u64, u64)>> {
    let header_info = read_header(src)?;
    let header_line = src.line();
    let Some(vertex_index) = header_info.elements.iter().position(|e| e.name == "vertex") else {
        return Err(super::error::Located::at(
            header_line,
            super::ReadProblem::NoCoordinates("no `vertex` element".into()),
        ));
    };
    let map = vertex_map(&header_info.elements[vertex_index], header_line)?;
    if let Some(origin) = header_info.origin {
        builder.set_origin(origin);
    }
    match header_info.body {
        Body::Ascii => read_ascii(src, builder, &header_info.elements[..=vertex_index], &map),
        Body::LittleEndian | Body::BigEndian => read_binary(
            src,
            builder,
            &header_info.elements[..=vertex_index],
            &map,
            header_info.body == Body::BigEndian,
        ),
    }?;
    Ok(None)
}

fn read_binary<R: Read>(
    src: &mut Source<R>,
    builder: &mut CloudBuilder,
    elements: &[Element],
    map: &VertexMap,
    big_endian: bool,
) -> ReadResult<()> {
    let Some((vertex, before)) = elements.split_last() else {
        return Ok(());
    };
    for element in before {
        skip_binary_element(src, element, big_endian)?;
    }
    let min = vertex.min_binary_size().max(1) as u64;
    if vertex.count.saturating_mul(min) > src.remaining() {
        return Err(truncated(
            src.byte(),
            format!(
                "header declares {} vertices of at least {min} bytes but only {} bytes follow",
                vertex.count,
                src.remaining()
            ),
        ));
    }
    let capacity = usize::try_from(vertex.count).unwrap_or(usize::MAX);
    builder.prepare(
        map.normal.is_some(),
        map.intensity.is_some(),
        capacity,
        src.byte(),
    )?;
    let (offsets, types) = property_layout(vertex);
    match vertex.fixed_stride() {
        Some(stride) => {
            let get = |record: &[u8], i: usize| types[i].decode(&record[offsets[i]..], big_endian);
            let get32 =
                |record: &[u8], i: usize| types[i].decode_f32(&record[offsets[i]..], big_endian);
            for_each_record(src, vertex.count, stride, "vertex data", |record| {
                push_vertex(builder, map, |i| get(record, i), |i| get32(record, i));
            })
        }
        None => {
            // A list inside the vertex element: records vary in size.
            let mut values = vec![0f64; vertex.properties.len()];
            for _ in 0..vertex.count {
                for (slot, property) in values.iter_mut().zip(&vertex.properties) {
                    *slot = read_binary_property(src, property.kind, big_endian)?;
                }
                push_vertex(
                    builder,
                    map,
                    |i| values[i],
                    |i| {
                        #[allow(clippy::cast_possible_truncation)]
                        let v = values[i] as f32;
                        v
                    },
                );
            }
            Ok(())
        }
    }
}

/// Byte offsets and types of the scalar properties of a fixed-size record.
fn property_layout(element: &Element) -> (Vec<usize>, Vec<Scalar>) {
    let mut offsets = Vec::with_capacity(element.properties.len());
    let mut types = Vec::with_capacity(element.properties.len());
    let mut offset = 0;
    for property in &element.properties {
        offsets.push(offset);
        let ty = match property.kind {
            Kind::Scalar(s) => s,
            Kind::List { count, .. } => count,
        };
        types.push(ty);
        offset += ty.size();
    }
    (offsets, types)
}

#[inline]
fn push_vertex(
    builder: &mut CloudBuilder,
    map: &VertexMap,
    get: impl Fn(usize) -> f64,
    get32: impl Fn(usize) -> f32,
) {
    let normal = map
        .normal
        .map_or([0.0; 3], |n| [get32(n[0]), get32(n[1]), get32(n[2])]);
    let intensity = map.intensity.map_or(0.0, &get32);
    if map.xyz_f32 {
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

fn read_binary_property<R: Read>(
    src: &mut Source<R>,
    kind: Kind,
    big_endian: bool,
) -> ReadResult<f64> {
    let mut buf = [0u8; 8];
    match kind {
        Kind::Scalar(s) => {
            src.read_exact(&mut buf[..s.size()], "vertex property")?;
            Ok(s.decode(&buf, big_endian))
        }
        Kind::List { count, item } => {
            let at = src.byte();
            src.read_exact(&mut buf[..count.size()], "list count")?;
            let n = list_len(count.decode(&buf, big_endian), at)?;
            src.skip(n * item.size() as u64, "list items")?;
            Ok(0.0)
        }
    }
}

fn list_len(raw: f64, at: Position) -> ReadResult<u64> {
    if raw < 0.0 || raw.fract() != 0.0 {
        return Err(value(at, format!("list length {raw} is negative")));
    }
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    Ok(raw as u64)
}

fn skip_binary_element<R: Read>(
    src: &mut Source<R>,
    element: &Element,
    big_endian: bool,
) -> ReadResult<()> {
    if let Some(stride) = element.fixed_stride() {
        let bytes = element.count.saturating_mul(stride as u64);
        return src.skip(bytes, &format!("element {}", element.name));
    }
    for _ in 0..element.count {
        for property in &element.properties {
            read_binary_property(src, property.kind, big_endian)?;
        }
    }
    Ok(())
}

/// Whitespace-separated tokens across lines, remembering the line.
struct Tokens<'s, R> {
    src: &'s mut Source<R>,
    line: String,
    cursor: usize,
}

impl<'s, R: Read> Tokens<'s, R> {
    fn new(src: &'s mut Source<R>) -> Self {
        Self {
            src,
            line: String::new(),
            cursor: 0,
        }
    }

    /// The next token and the line it is on.
    fn next(&mut self, what: &str) -> ReadResult<(Position, &str)> {
        loop {
            let rest = &self.line[self.cursor..];
            let trimmed = rest.trim_start();
            if !trimmed.is_empty() {
                let start = self.cursor + (rest.len() - trimmed.len());
                let end = trimmed
                    .find(char::is_whitespace)
                    .map_or(self.line.len(), |e| start + e);
                self.cursor = end;
                return Ok((self.src.line(), &self.line[start..end]));
            }
            if !self.src.read_line(&mut self.line)? {
                return Err(truncated(
                    Position::Line(line_number(self.src.line()) + 1),
                    format!("file ends before {what}"),
                ));
            }
            self.cursor = 0;
        }
    }
}

fn line_number(p: Position) -> u64 {
    match p {
        Position::Line(l) => l,
        _ => 0,
    }
}

fn read_ascii<R: Read>(
    src: &mut Source<R>,
    builder: &mut CloudBuilder,
    elements: &[Element],
    map: &VertexMap,
) -> ReadResult<()> {
    let Some((vertex, before)) = elements.split_last() else {
        return Ok(());
    };
    // Each value takes at least one digit and one separator.
    let min_bytes = (2 * vertex.properties.len()).max(2) as u64;
    let capacity = usize::try_from(vertex.count.min(src.remaining() / min_bytes)).unwrap_or(0);
    builder.prepare(
        map.normal.is_some(),
        map.intensity.is_some(),
        capacity,
        src.line(),
    )?;
    let mut tokens = Tokens::new(src);
    for element in before {
        for index in 0..element.count {
            for property in &element.properties {
                skip_ascii_property(&mut tokens, property, &element.name, index)?;
            }
        }
    }
    let mut values = vec![0f64; vertex.properties.len()];
    let mut values32 = vec![0f32; vertex.properties.len()];
    for index in 0..vertex.count {
        for (slot, property) in vertex.properties.iter().enumerate() {
            match property.kind {
                Kind::Scalar(ty) => {
                    let what = || format!("vertex {index} property {}", property.name);
                    let (at, token) = tokens.next(&what())?;
                    let parsed = ty.parse_text(token);
                    let Some(v) = parsed else {
                        return Err(value(at, format!("{}: {token:?} is not a number", what())));
                    };
                    values[slot] = v;
                    // Parse floats straight to f32 as well, so that a file of
                    // f32 values read with a zero origin keeps them bit for bit.
                    #[allow(clippy::cast_possible_truncation)]
                    let v32 = if ty.is_integer() {
                        v as f32
                    } else {
                        parse_f32(token).unwrap_or(v as f32)
                    };
                    values32[slot] = v32;
                }
                Kind::List { .. } => skip_ascii_property(&mut tokens, property, "vertex", index)?,
            }
        }
        push_text_vertex(builder, map, &values, &values32);
    }
    Ok(())
}

/// Pushes one text vertex: with a zero origin the `f32` parse is stored
/// directly (what an `f32` reader such as PCL would hold).
fn push_text_vertex(builder: &mut CloudBuilder, map: &VertexMap, values: &[f64], values32: &[f32]) {
    let normal = map.normal.map_or([0.0; 3], |n| {
        [values32[n[0]], values32[n[1]], values32[n[2]]]
    });
    let intensity = map.intensity.map_or(0.0, |i| values32[i]);
    let p64 = [values[map.xyz[0]], values[map.xyz[1]], values[map.xyz[2]]];
    push_text_point(
        builder,
        p64,
        [
            values32[map.xyz[0]],
            values32[map.xyz[1]],
            values32[map.xyz[2]],
        ],
        normal,
        intensity,
    );
}

/// Shared by the text readers: chooses between the `f32` and `f64` parse of
/// a point depending on the origin.
pub(crate) fn push_text_point(
    builder: &mut CloudBuilder,
    p64: [f64; 3],
    p32: [f32; 3],
    normal: [f32; 3],
    intensity: f32,
) {
    let origin = builder.origin().unwrap_or_else(|| super::origin_for(p64));
    if origin == [0.0; 3] && !builder.wants_exact() {
        builder.push_f32(p32, normal, intensity);
    } else if origin == [0.0; 3] {
        // Keep the f64 text value for exact peers, store the f32 parse.
        builder.push_f32_with_exact(p32, p64, normal, intensity);
    } else {
        builder.push_f64(p64, normal, intensity);
    }
}

fn skip_ascii_property<R: Read>(
    tokens: &mut Tokens<'_, R>,
    property: &Property,
    element: &str,
    index: u64,
) -> ReadResult<()> {
    let what = || format!("{element} {index} property {}", property.name);
    match property.kind {
        Kind::Scalar(_) => {
            tokens.next(&what())?;
        }
        Kind::List { count, .. } => {
            let (at, token) = tokens.next(&what())?;
            let n = count
                .parse_text(token)
                .ok_or_else(|| value(at, format!("{}: list length {token:?}", what())))?;
            for _ in 0..list_len(n, at)? {
                tokens.next(&what())?;
            }
        }
    }
    Ok(())
}

pub(crate) fn write(
    out: &mut impl Write,
    cloud: &PointCloud,
    encoding: Encoding,
) -> std::io::Result<()> {
    let format = match encoding {
        Encoding::Ascii => "ascii",
        Encoding::Binary | Encoding::Compressed => "binary_little_endian",
        Encoding::BinaryBigEndian => "binary_big_endian",
    };
    let wide = cloud.origin() != [0.0; 3];
    let coord = if wide { "double" } else { "float" };
    writeln!(out, "ply\nformat {format} 1.0\ncomment written by mobiscan")?;
    if let Some(comment) = super::origin_comment(cloud) {
        writeln!(out, "comment {comment}")?;
    }
    writeln!(out, "element vertex {}", cloud.len())?;
    for axis in ["x", "y", "z"] {
        writeln!(out, "property {coord} {axis}")?;
    }
    if cloud.normals().is_some() {
        writeln!(
            out,
            "property float nx\nproperty float ny\nproperty float nz"
        )?;
    }
    if cloud.intensities().is_some() {
        writeln!(out, "property float intensity")?;
    }
    writeln!(out, "end_header")?;
    let big = encoding == Encoding::BinaryBigEndian;
    let f32_bytes = |v: f32| {
        if big {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        }
    };
    for i in 0..cloud.len() {
        if encoding == Encoding::Ascii {
            write_position_text(out, cloud, i)?;
            if let Some(n) = cloud.normals() {
                write!(out, " {} {} {}", n[i][0], n[i][1], n[i][2])?;
            }
            if let Some(v) = cloud.intensities() {
                write!(out, " {}", v[i])?;
            }
            writeln!(out)?;
            continue;
        }
        if wide {
            for c in cloud.point_in_frame(i) {
                out.write_all(&if big {
                    c.to_be_bytes()
                } else {
                    c.to_le_bytes()
                })?;
            }
        } else {
            for c in cloud.positions()[i] {
                out.write_all(&f32_bytes(c))?;
            }
        }
        if let Some(n) = cloud.normals() {
            for c in n[i] {
                out.write_all(&f32_bytes(c))?;
            }
        }
        if let Some(v) = cloud.intensities() {
            out.write_all(&f32_bytes(v[i]))?;
        }
    }
    Ok(())
}
