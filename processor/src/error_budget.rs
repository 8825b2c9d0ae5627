//! The thesis's error budget (8.1.2, Table 7): propagated error = per-axis sensor error × chain length,
//! the chain counted from the anchor, both ends included.

use mocap_body::Body;

/// Per-axis sensor error in degrees, in the thesis's order: pitch, roll, yaw.
pub type AxisError = [f64; 3];

/// Table 5, Madgwick filter: static error per axis (pitch, roll, yaw).
pub const MADGWICK_STATIC: AxisError = [0.581, 0.502, 1.073];
/// Table 6, Madgwick filter: dynamic error per axis (pitch, roll, yaw).
pub const MADGWICK_DYNAMIC: AxisError = [0.625, 0.668, 1.110];

#[derive(Debug, Clone, PartialEq)]
pub struct BudgetRow {
    pub node: String,
    pub chain_length: usize,
    pub static_err: AxisError,
    pub dynamic_err: AxisError,
}

pub fn error_budget(body: &Body, static_err: AxisError, dynamic_err: AxisError) -> Vec<BudgetRow> {
    (0..body.nodes().len())
        .map(|i| {
            let l = body.chain_length(i);
            let mul = |e: AxisError| e.map(|v| v * l as f64);
            BudgetRow { node: body.nodes()[i].id.clone(), chain_length: l, static_err: mul(static_err), dynamic_err: mul(dynamic_err) }
        })
        .collect()
}

/// Table 7's layout: tab-separated, vectors `[pitch, roll, yaw]` with 3 decimals.
pub fn format_table(rows: &[BudgetRow]) -> String {
    let v = |e: &AxisError| format!("[{:.3}, {:.3}, {:.3}]", e[0], e[1], e[2]);
    let mut s = String::from("Node\tChain Length\tStatic Error (°)\tDynamic Error (°)\n");
    for r in rows {
        s.push_str(&format!("{}\t{}\t{}\t{}\n", r.node, r.chain_length, v(&r.static_err), v(&r.dynamic_err)));
    }
    s
}
