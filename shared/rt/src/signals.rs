//! SIGINT/SIGTERM as a flag the loops poll, so every process shuts down through one code path
//! (the 10 ms loop checks the flag once per cycle; nothing is done inside the handler).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};

fn flag() -> &'static Arc<AtomicBool> {
    static STOP: OnceLock<Arc<AtomicBool>> = OnceLock::new();
    STOP.get_or_init(|| Arc::new(AtomicBool::new(false)))
}

/// Installs handlers for SIGINT and SIGTERM that set the stop flag.
pub fn install_stop_handlers() {
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        // Registration only fails for signals that cannot be handled, which these two can.
        let _ = signal_hook::flag::register(sig, Arc::clone(flag()));
    }
}

/// True once SIGINT or SIGTERM arrived.
pub fn stop_requested() -> bool {
    flag().load(Ordering::SeqCst)
}
