//! Recorded datasets (simulator output or flight logs): `vectors.imv`, `meta.json`, CSV files.
