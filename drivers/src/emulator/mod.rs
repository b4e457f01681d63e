//! Device-side emulators of each protocol, used by the virtual cell and the tests.
