//! `rt-control replay TRACE`: runs the controller again over a recorded
//! input trace and checks every cycle's output hash against the recording.

use anyhow::{Context, Result, bail};
use mobiscan_rt_control::controller::{Controller, CycleOutput};
use mobiscan_rt_control::trace::TraceReader;
use mobiscan_shared::config::RobotConfig;
use serde_json::json;
use std::path::Path;

pub(crate) fn replay(path: &Path, json_out: bool) -> Result<()> {
    let data = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let reader = TraceReader::parse(data).with_context(|| format!("{}", path.display()))?;
    let cfg = RobotConfig::from_yaml_str(
        reader.config_yaml(),
        &format!("{} (embedded config)", path.display()),
    )?;
    let mut c = Controller::new(&cfg, reader.options().clone())?;
    let mut out = CycleOutput::default();
    let mut cycles = 0u64;
    let mut mismatches = 0u64;
    let mut first_mismatch: Option<u64> = None;
    let mut chain: u64 = 0xcbf2_9ce4_8422_2325;
    for rec in reader.cycles() {
        let rec = rec.with_context(|| format!("{}", path.display()))?;
        c.step(&rec.input(), &mut out);
        let _ = c.take_events();
        let h = out.hash();
        chain = (chain ^ h).wrapping_mul(0x0000_0100_0000_01B3);
        if h != rec.out_hash {
            mismatches += 1;
            first_mismatch.get_or_insert(rec.cycle);
        }
        cycles += 1;
    }
    let p = c.pose();
    let v = json!({
        "cycles": cycles,
        "mismatches": mismatches,
        "first_mismatch_cycle": first_mismatch,
        "output_chain_hash": format!("{chain:016x}"),
        "phase": c.phase(),
        "pose": {"x": p.x, "y": p.y, "theta": p.theta},
        "faults_latched": c.report().latched().collect::<Vec<_>>(),
    });
    if json_out {
        println!("{v}");
    } else {
        eprintln!("replayed {cycles} cycles: {mismatches} output mismatches (chain {chain:016x})");
    }
    if mismatches > 0 {
        bail!(
            "{}: {mismatches} cycles differ, first at cycle {:?}",
            path.display(),
            first_mismatch
        );
    }
    Ok(())
}
