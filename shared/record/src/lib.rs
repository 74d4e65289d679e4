//! The MCAP recording of the stack: one record type per bus topic with its JSON schema
//! ([`record`]), and the reader that checks a file's completeness and gives the messages back
//! bit for bit ([`reader`]). Written by osl-logger; read by the replay backend, osl-mcap-csv and
//! the tools.

pub mod bus;
pub mod reader;
pub mod record;
