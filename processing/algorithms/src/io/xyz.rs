//! XYZ text clouds: `x y z` (or `x y z nx ny nz` for `.xyzn`) per line.
//!
//! Values may be separated by spaces, tabs, commas or semicolons; blank lines
//! and lines starting with `#` or `//` are skipped; columns beyond those used
//! are ignored (colour, intensity from other tools).

use std::io::{Read, Write};

use super::error::{ReadResult, value};
use super::source::{Source, parse_f32, parse_float};
use super::{CloudBuilder, write_position_text};
use crate::cloud::PointCloud;

pub(crate) fn read<R: Read>(
    src: &mut Source<R>,
    builder: &mut CloudBuilder,
    with_normals: bool,
) -> ReadResult<Option<(u64, u64)>> {
    // "0 0 0\n" is the shortest point line.
    let capacity = usize::try_from(src.remaining() / 6).unwrap_or(0);
    builder.prepare(with_normals, false, capacity, src.line())?;
    let needed = if with_normals { 6 } else { 3 };
    let mut line = String::new();
    while src.read_line(&mut line)? {
        let trimmed = line.trim();
        if let Some(comment) = trimmed.strip_prefix('#') {
            if let Some(o) = super::parse_origin_comment(comment)
                && builder.origin().is_none()
            {
                builder.set_origin(o);
            }
            continue;
        }
        if trimmed.is_empty() || trimmed.starts_with("//") {
            continue;
        }
        let tokens: Vec<&str> = trimmed
            .split(|c: char| c.is_whitespace() || c == ',' || c == ';')
            .filter(|t| !t.is_empty())
            .collect();
        let at = src.line();
        if tokens.len() < needed {
            return Err(value(
                at,
                format!("expected {needed} numbers, found {}", tokens.len()),
            ));
        }
        let mut p64 = [0f64; 3];
        let mut p32 = [0f32; 3];
        for axis in 0..3 {
            let token = tokens[axis];
            p64[axis] = parse_float(token)
                .ok_or_else(|| value(at, format!("{token:?} is not a number")))?;
            #[allow(clippy::cast_possible_truncation)]
            let fallback = p64[axis] as f32;
            p32[axis] = parse_f32(token).unwrap_or(fallback);
        }
        let mut normal = [0f32; 3];
        if with_normals {
            for axis in 0..3 {
                let token = tokens[3 + axis];
                normal[axis] = parse_f32(token)
                    .ok_or_else(|| value(at, format!("normal {token:?} is not a number")))?;
            }
        }
        super::ply::push_text_point(builder, p64, p32, normal, 0.0);
    }
    Ok(None)
}

pub(crate) fn write(
    out: &mut impl Write,
    cloud: &PointCloud,
    with_normals: bool,
) -> std::io::Result<()> {
    for i in 0..cloud.len() {
        write_position_text(out, cloud, i)?;
        if with_normals {
            let n = cloud.normals().map_or([0.0; 3], |n| n[i]);
            write!(out, " {} {} {}", n[0], n[1], n[2])?;
        }
        writeln!(out)?;
    }
    Ok(())
}
