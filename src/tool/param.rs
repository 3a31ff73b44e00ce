//! `piflow param`: describe the parameter table, or list / get / set the
//! parameters of a running sensor over MAVLink.

use std::path::PathBuf;
use std::time::Duration;

use clap::{Args, Subcommand};

use crate::link::client::{Client, ClientError};
use crate::link::signing::read_key_file;
use crate::link::transport::LinkUrl;
use crate::params::{self, Apply, ParamKind, TABLE};

/// Arguments of `piflow param`.
#[derive(Args, Debug)]
pub struct ParamArgs {
    /// Link to the sensor (`udpout:HOST:PORT`, `udpin:HOST:PORT`, `serial:/dev/ttyX:BAUD`).
    #[arg(long, value_name = "URL", global = true)]
    link: Option<String>,
    /// Component id of the sensor (0: the first that sends a HEARTBEAT).
    #[arg(long, default_value_t = 0, global = true)]
    component: u8,
    /// Seconds to wait for the sensor and for each answer.
    #[arg(long, default_value_t = 5.0, global = true)]
    timeout: f64,
    /// MAVLink 2 signing key file (32 raw bytes or 64 hex digits), for a
    /// sensor with `signing.key` in its data directory.
    #[arg(long, value_name = "FILE", global = true)]
    signing_key: Option<PathBuf>,
    /// What to do.
    #[command(subcommand)]
    action: Action,
}

#[derive(Subcommand, Debug)]
enum Action {
    /// Print the parameter table (no sensor needed). "(restart)" marks the
    /// parameters that take effect at the next start of piflowd; the others
    /// act at once, "(read-only)" ones report a fact.
    Describe {
        /// Markdown, as in docs/parameters.md.
        #[arg(long)]
        markdown: bool,
    },
    /// Download and print every parameter.
    List,
    /// Print one parameter.
    Get {
        /// Parameter name.
        name: String,
    },
    /// Set one parameter and print the value the sensor then holds.
    Set {
        /// Parameter name.
        name: String,
        /// New value.
        value: String,
    },
}

/// Runs `piflow param`.
pub fn run(args: &ParamArgs) -> Result<(), ClientError> {
    if let Action::Describe { markdown } = args.action {
        print!(
            "{}",
            if markdown {
                params::describe_markdown()
            } else {
                describe_text()
            }
        );
        return Ok(());
    }
    let url: LinkUrl = args
        .link
        .as_deref()
        .ok_or_else(|| ClientError::Input("--link URL is required to talk to a sensor".into()))?
        .parse()
        .map_err(|e: crate::link::transport::UrlError| ClientError::Input(e.to_string()))?;
    if !(args.timeout.is_finite() && args.timeout > 0.0) {
        return Err(ClientError::Input(format!(
            "--timeout {}: must be positive",
            args.timeout
        )));
    }
    let timeout = Duration::from_secs_f64(args.timeout);
    let key = match &args.signing_key {
        Some(path) => Some(read_key_file(path).map_err(|e| ClientError::Input(e.to_string()))?),
        None => None,
    };
    let mut client = Client::connect_signed(&url, args.component, timeout, key.as_ref())?;
    match &args.action {
        Action::List => {
            for e in client.list()? {
                println!("{e}");
            }
        }
        Action::Get { name } => println!("{}", client.get(name)?),
        Action::Set { name, value } => println!("{}", client.set(name, value)?),
        Action::Describe { .. } => {}
    }
    Ok(())
}

/// The table as plain text, one parameter per line.
fn describe_text() -> String {
    let mut s = String::new();
    for (i, d) in TABLE.iter().enumerate() {
        let kind = match d.kind {
            ParamKind::Int => "INT32",
            ParamKind::Real => "REAL32",
        };
        let range = if d.allowed.is_empty() {
            format!(
                "{}..{}",
                params::format_value(d, d.min),
                params::format_value(d, d.max)
            )
        } else {
            let v: Vec<String> = d
                .allowed
                .iter()
                .map(|a| params::format_value(d, *a))
                .collect();
            v.join("|")
        };
        s.push_str(&format!(
            "{i:>3} {:<16} {kind:<6} {range:<22} default {:<10} {:<6}{} {}\n",
            d.name,
            params::format_value(d, d.default),
            d.unit,
            match (d.read_only, d.apply) {
                (true, _) => " (read-only)",
                (false, Apply::Restart) => " (restart)",
                (false, Apply::Live) => "",
            },
            d.description
        ));
    }
    s
}
