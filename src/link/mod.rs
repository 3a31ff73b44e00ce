//! MAVLink: message building, parameter service, commands, transports.
