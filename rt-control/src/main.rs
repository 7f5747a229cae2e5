//! `rt-control`: the deterministic control process.

fn main() -> anyhow::Result<()> {
    anyhow::bail!("rt-control: the control process is not built yet (see issue 4)")
}
