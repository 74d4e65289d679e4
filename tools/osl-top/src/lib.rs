//! `osl-top`: a live, read-only monitor of a running osl-rt stack.
//!
//! It only subscribes (frames, commands, estimates, status, supervisor state) and lists the
//! stack's nodes; it never publishes, so it cannot command the leg. The state ([`app::App`]) is fed
//! by the bus and drawn by [`ui::draw`], which tests render on ratatui's `TestBackend`.

pub mod app;
pub mod ui;
