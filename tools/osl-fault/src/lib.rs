//! osl-fault: injects faults into a running osl-rt stack and judges the reaction from what hwio
//! reports it applied (its per-cycle [`CycleTrace`](osl_msgs::CycleTrace), the black-box truth of what reached the
//! actuators), the supervisor's states and the simulator's fall count.
//!
//! Faults come in three kinds:
//! * **hooks** inside the services (inference: late, NaN, out of range, frozen, wrong seq, and
//!   the in-range torque bias, gain error, ankle sign flip and output drift; sensors: dropout,
//!   stuck, spike, NaN, load-cell saturation, and the in-range frame delay, load-cell offset,
//!   IMU bias and encoder offset; the corruptions themselves are `osl_faults`), requested over the bus with a
//!   [`FaultCommand`](osl_msgs::FaultCommand). The hooks exist only when the rt-config says `[faults] enabled = true`,
//!   which is refused on hardware configurations;
//! * **signals** to real processes: SIGKILL and SIGSTOP of osl-infer, SIGKILL of osl-hwio and
//!   of osl-supervisor;
//! * **environment**: every core busy (CPU hog), iceoryx2 state left by a stack killed at once.
//!
//! The same code runs the system tests (`tests/tests/fault*.rs`) and `osl-fault matrix`. What a
//! content fault did to the gait is measured in-process against a clean twin ([`twin_run`]),
//! and so is what missed deadlines cost with and without a bounded hold ([`misses`]).

mod catalogue;
mod evaluation;
mod harness;
mod hog;
mod matrix;
pub mod misses;
mod observer;
mod stack;
mod twin;

pub use catalogue::{
    CPU_HOG, DETECT_SLACK_MS, FROZEN_FAULT_MS, Fault, GaitPhase, HOOK_FAULT_MS, SUPERVISOR_GAP,
    SWAP_MODELS, target_name,
};
pub use evaluation::{
    EvalParams, RunResult, SHORT_WINDOW_CYCLES, WINDOW_STRIKES, evaluate, window_closed,
};
pub use harness::{Harness, run_cases};
pub use hog::CpuHog;
pub use matrix::{
    MAX_FAILED_IN_A_ROW, MatrixOptions, MatrixRow, Progress, ResultsFile, Stat, matrix,
    matrix_json, matrix_markdown, run_cell,
};
pub use observer::{Log, Observer, inject_once};
pub use stack::{StackRun, faults_config, infer_names, signal_node, stack_pids};
pub use twin::{GaitRow, TwinParams, TwinResult, gait_markdown, gait_matrix, has_twin, twin_run};
