//! The output envelope: a runtime-assurance check (Simplex style) of what the policy asks the
//! joints for, against what the demonstrator delivered in the same sensed state.
//!
//! The policy is trusted only inside the envelope of its training data. The table is learned
//! offline from the demonstrations (`osl-ml envelope`): for each cell of axial load (body
//! weights), knee angle, ankle angle and knee velocity, the range of the torque per kg the demonstrator
//! delivered there, over every subject and mode (the mode is not known at run time: no
//! classifier). At run time [`EnvelopeMonitor`] evaluates the command at the frame's joint
//! state and calls it outside when either joint leaves its cell's range by more than the
//! tolerance for `cycles` cycles in a row. A plausible-looking but wrong torque (a bias, a gain
//! error, a flipped sign) is what the per-value limits of the gate cannot see; its cost is
//! measured in docs/supervision.md (§ output envelope).

use osl_msgs::{ActuatorCommand, SensorFrame};
use serde::{Deserialize, Serialize};

/// Schema tag of [`EnvelopeTable`] files.
pub const SCHEMA: &str = "osl-envelope/1";

/// Standard gravity, m/s² (body weights of the load axis).
const G: f32 = 9.81;

/// The learned envelope: bin edges of the four state axes and, per cell, the delivered torque
/// range of each joint. Cells are indexed load-major:
/// `((l * knee_bins + k) * ankle_bins + a) * velocity_bins + v`, with `n` edges giving `n + 1`
/// bins (below the first edge, between edges, above the last).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvelopeTable {
    /// [`SCHEMA`].
    pub schema: String,
    /// Axial-load bin edges, body weights, ascending.
    pub load_edges_bw: Vec<f32>,
    /// Knee-angle bin edges, rad, ascending.
    pub knee_edges_rad: Vec<f32>,
    /// Ankle-angle bin edges, rad, ascending.
    pub ankle_edges_rad: Vec<f32>,
    /// Knee-velocity bin edges, rad/s, ascending (none: one bin).
    #[serde(default)]
    pub knee_vel_edges_rad_s: Vec<f32>,
    /// Per cell: knee lowest, knee highest, ankle lowest, ankle highest delivered torque, Nm/kg.
    /// A cell with too few samples of its own holds its load band's range.
    pub cells: Vec<[f32; 4]>,
    /// Samples seen per cell when it was learned (0: filled from its load band).
    pub samples: Vec<u32>,
    /// Where it was learned from (dataset file and its SHA-256, sample count).
    pub source: String,
}

impl EnvelopeTable {
    /// Number of cells the edges define.
    pub fn cell_count(&self) -> usize {
        (self.load_edges_bw.len() + 1)
            * (self.knee_edges_rad.len() + 1)
            * (self.ankle_edges_rad.len() + 1)
            * (self.knee_vel_edges_rad_s.len() + 1)
    }

    /// Checks the table's shape: the schema, ascending finite edges, one finite ordered range and
    /// one sample count per cell. The error says which part is wrong.
    pub fn validate(&self) -> Result<(), String> {
        if self.schema != SCHEMA {
            return Err(format!("schema {:?}, expected {SCHEMA:?}", self.schema));
        }
        for (name, e, least) in [
            ("load_edges_bw", &self.load_edges_bw, 1),
            ("knee_edges_rad", &self.knee_edges_rad, 1),
            ("ankle_edges_rad", &self.ankle_edges_rad, 1),
            ("knee_vel_edges_rad_s", &self.knee_vel_edges_rad_s, 0),
        ] {
            if e.len() < least || e.len() > 32 {
                return Err(format!("{name}: {least} to 32 edges, found {}", e.len()));
            }
            if e.iter().any(|x| !x.is_finite()) || e.windows(2).any(|w| w[0] >= w[1]) {
                return Err(format!("{name}: edges must be finite and ascending"));
            }
        }
        let n = self.cell_count();
        if self.cells.len() != n || self.samples.len() != n {
            return Err(format!(
                "{n} cells expected from the edges, found {} ranges and {} sample counts",
                self.cells.len(),
                self.samples.len()
            ));
        }
        if let Some(i) = self
            .cells
            .iter()
            .position(|c| c.iter().any(|x| !x.is_finite()) || c[0] > c[1] || c[2] > c[3])
        {
            return Err(format!(
                "cell {i}: ranges must be finite with low <= high, found {:?}",
                self.cells[i]
            ));
        }
        Ok(())
    }

    /// How far (Nm/kg) the torques per kg `knee` and `ankle` are outside cell `cell`'s ranges,
    /// the larger of the two joints; 0 inside.
    pub fn excess(&self, cell: usize, knee: f32, ankle: f32) -> f32 {
        let c = self.cells[cell];
        excess(knee, c[0], c[1]).max(excess(ankle, c[2], c[3]))
    }

    /// Index of the cell of a state (load in body weights, angles in rad, knee velocity in
    /// rad/s).
    pub fn cell(&self, load_bw: f32, knee_rad: f32, ankle_rad: f32, knee_vel: f32) -> usize {
        let l = bin(&self.load_edges_bw, load_bw);
        let k = bin(&self.knee_edges_rad, knee_rad);
        let a = bin(&self.ankle_edges_rad, ankle_rad);
        let v = bin(&self.knee_vel_edges_rad_s, knee_vel);
        let lka = (l * (self.knee_edges_rad.len() + 1) + k) * (self.ankle_edges_rad.len() + 1) + a;
        lka * (self.knee_vel_edges_rad_s.len() + 1) + v
    }
}

/// The bin of `x` among `edges` (0: below the first; NaN falls in bin 0).
fn bin(edges: &[f32], x: f32) -> usize {
    edges.iter().take_while(|e| x >= **e).count()
}

/// How far outside a range a value is (0 inside).
fn excess(x: f32, lo: f32, hi: f32) -> f32 {
    (lo - x).max(x - hi).max(0.0)
}

/// The run-time check of an [`EnvelopeTable`] for one user. Allocation-free after
/// construction.
#[derive(Debug, Clone)]
pub struct EnvelopeMonitor {
    table: EnvelopeTable,
    mass_kg: f32,
    tol_nm_per_kg: f32,
    cycles: u32,
    /// Consecutive judged cycles outside.
    outside: u32,
    /// Cycles judged outside (after the `cycles` in a row).
    refusals: u64,
}

impl EnvelopeMonitor {
    /// The monitor of `table` (validated) for a user of `mass_kg`; a joint more than
    /// `tol_nm_per_kg` outside its cell's range for `cycles` cycles in a row (at least 1) is
    /// outside.
    pub fn new(table: EnvelopeTable, mass_kg: f32, tol_nm_per_kg: f32, cycles: u32) -> Self {
        EnvelopeMonitor {
            table,
            mass_kg,
            tol_nm_per_kg,
            cycles: cycles.max(1),
            outside: 0,
            refusals: 0,
        }
    }

    /// How far (Nm/kg) the torques `tau_nm` (knee, ankle) at the frame's state are outside
    /// their cell's range, the larger of the two joints; 0 inside.
    pub fn excess(&self, frame: &SensorFrame, tau_nm: [f32; 2]) -> f32 {
        let load_bw = frame.axial_load_n / (self.mass_kg * G);
        let t = &self.table;
        let cell = t.cell(
            load_bw,
            frame.knee_pos(),
            frame.ankle_pos(),
            frame.knee_vel(),
        );
        t.excess(cell, tau_nm[0] / self.mass_kg, tau_nm[1] / self.mass_kg)
    }

    /// Feeds this cycle's frame and the command that answers it (`None`: nothing to judge, the
    /// count so far is kept); true when the command is outside the envelope.
    pub fn update(&mut self, frame: &SensorFrame, cmd: Option<&ActuatorCommand>) -> bool {
        let Some(c) = cmd else {
            return false;
        };
        let tau = [
            c.knee.torque_at(frame.knee_pos(), frame.knee_vel()),
            c.ankle.torque_at(frame.ankle_pos(), frame.ankle_vel()),
        ];
        let [Some(k), Some(a)] = tau else {
            // An unknown joint mode: the gate refuses it on its own.
            return false;
        };
        let e = self.excess(frame, [k, a]);
        // NaN (a non-finite command, refused by the gate) counts as inside here.
        if e > self.tol_nm_per_kg {
            self.outside = self.outside.saturating_add(1);
        } else {
            self.outside = 0;
        }
        let out = self.outside >= self.cycles;
        self.refusals += u64::from(out);
        out
    }

    /// Cycles judged outside so far.
    pub fn refusals(&self) -> u64 {
        self.refusals
    }

    /// The table.
    pub fn table(&self) -> &EnvelopeTable {
        &self.table
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use osl_msgs::{JointCommand, JointMode, ch};

    /// Two load bins, one knee and one ankle edge: 8 cells; swing cells allow ±0.1 Nm/kg,
    /// loaded cells 0..1 Nm/kg at the knee and 0..1.5 at the ankle.
    fn table() -> EnvelopeTable {
        let mut cells = Vec::new();
        for l in 0..2 {
            for _ in 0..4 {
                cells.push(if l == 0 {
                    [-0.1, 0.1, -0.1, 0.1]
                } else {
                    [0.0, 1.0, 0.0, 1.5]
                });
            }
        }
        EnvelopeTable {
            schema: SCHEMA.into(),
            load_edges_bw: vec![0.2],
            knee_edges_rad: vec![0.5],
            ankle_edges_rad: vec![0.0],
            knee_vel_edges_rad_s: Vec::new(),
            cells,
            samples: vec![100; 8],
            source: "test".into(),
        }
    }

    fn frame(load_bw: f32, knee: f32, ankle: f32) -> SensorFrame {
        let mut f = SensorFrame {
            axial_load_n: load_bw * 70.0 * G,
            ..Default::default()
        };
        f.channels[ch::KNEE_POS] = knee;
        f.channels[ch::ANKLE_POS] = ankle;
        f
    }

    fn torques(knee_nm: f32, ankle_nm: f32) -> ActuatorCommand {
        let t = |tau| JointCommand {
            mode: JointMode::Torque as u8,
            tau_ff_nm: tau,
            ..Default::default()
        };
        ActuatorCommand {
            knee: t(knee_nm),
            ankle: t(ankle_nm),
            ..Default::default()
        }
    }

    #[test]
    fn cells_follow_the_edges() {
        let t = table();
        t.validate().expect("a good table");
        assert_eq!(t.cell(0.0, 0.0, -0.1, 0.0), 0);
        assert_eq!(t.cell(0.0, 0.0, 0.1, 0.0), 1);
        assert_eq!(t.cell(0.0, 1.0, -0.1, 0.0), 2);
        assert_eq!(t.cell(1.0, 1.0, 0.1, 0.0), 7);
        // Exactly on an edge: the upper bin.
        assert_eq!(t.cell(0.2, 0.5, 0.0, 0.0), 7);
        // A velocity axis splits every cell; the velocity is the fastest-varying index.
        let mut v = t.clone();
        v.knee_vel_edges_rad_s = vec![-1.0, 1.0];
        assert_eq!(v.cell_count(), 24);
        assert_eq!(v.cell(1.0, 1.0, 0.1, -2.0), 21);
        assert_eq!(v.cell(1.0, 1.0, 0.1, 2.0), 23);
    }

    #[test]
    fn a_bad_table_is_refused_naming_the_part() {
        let mut t = table();
        t.knee_edges_rad = vec![0.5, 0.4];
        assert!(
            t.validate()
                .expect_err("refused")
                .contains("knee_edges_rad")
        );
        let mut t = table();
        t.cells.pop();
        assert!(t.validate().expect_err("refused").contains("8 cells"));
        let mut t = table();
        t.cells[3] = [1.0, 0.0, 0.0, 0.0];
        assert!(t.validate().expect_err("refused").contains("cell 3"));
        let mut t = table();
        t.schema = "x".into();
        assert!(t.validate().expect_err("refused").contains("schema"));
    }

    #[test]
    fn inside_is_left_alone_and_a_lasting_excursion_is_outside() {
        let mut m = EnvelopeMonitor::new(table(), 70.0, 0.2, 3);
        let stance = frame(1.0, 0.2, 0.1);
        // Inside, and within the tolerance beyond the range: never outside.
        for _ in 0..100 {
            assert!(!m.update(&stance, Some(&torques(35.0, 70.0))));
            assert!(!m.update(&stance, Some(&torques(0.0, 1.6 * 70.0))));
        }
        // A knee torque 0.5 Nm/kg too high: outside from the third cycle on.
        let bad = torques(1.5 * 70.0, 70.0);
        assert!(!m.update(&stance, Some(&bad)));
        assert!(!m.update(&stance, Some(&bad)));
        assert!(m.update(&stance, Some(&bad)));
        assert!(m.update(&stance, Some(&bad)));
        // No command: nothing judged, the evidence is kept.
        assert!(!m.update(&stance, None));
        assert!(m.update(&stance, Some(&bad)));
        // Back inside clears it at once.
        assert!(!m.update(&stance, Some(&torques(35.0, 70.0))));
        assert!(!m.update(&stance, Some(&bad)));
        assert_eq!(m.refusals(), 3);
        // A flipped ankle sign in stance, and a stance torque in swing, are outside too.
        let mut m = EnvelopeMonitor::new(table(), 70.0, 0.2, 1);
        assert!(m.update(&stance, Some(&torques(35.0, -70.0))));
        assert!(m.update(&frame(0.0, 0.2, 0.1), Some(&torques(35.0, 0.0))));
    }

    #[test]
    fn impedance_commands_are_judged_at_the_frames_state() {
        let mut m = EnvelopeMonitor::new(table(), 70.0, 0.2, 1);
        let swing = frame(0.0, 0.6, 0.0);
        let imp = |target: f32| JointCommand {
            mode: JointMode::Impedance as u8,
            pos_rad: target,
            kp: 70.0,
            ..Default::default()
        };
        let cmd = |target| ActuatorCommand {
            knee: imp(target),
            ankle: imp(0.0),
            ..Default::default()
        };
        // 0.05 rad from the knee's angle: 3.5 Nm, 0.05 Nm/kg: inside.
        assert!(!m.update(&swing, Some(&cmd(0.65))));
        // 1 rad away: 1 Nm/kg, far outside the swing cells' ±0.1.
        assert!(m.update(&swing, Some(&cmd(1.6))));
    }
}
