//! operator-console
