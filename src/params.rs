//! The parameter table, validation and persistence.
