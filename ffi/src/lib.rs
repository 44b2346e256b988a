//! The C ABI of the tasktokens runtime (work in progress: see the project's issues).
