//! `tjy bag`: inspect MCAP bags.

use anyhow::Result;
use clap::{Args, Subcommand};
use std::path::PathBuf;

#[derive(Subcommand, Debug)]
pub enum BagCommand {
    /// Topics, types, counts, time span, size and compression of a bag (a `.mcap` file or
    /// a rosbag2 folder); damaged bags report what is damaged and what was recovered.
    Info(InfoArgs),
}

#[derive(Args, Debug)]
pub struct InfoArgs {
    pub bag: PathBuf,
    #[arg(long)]
    pub json: bool,
    /// Read every record even when the bag has a summary (finds damaged chunks).
    #[arg(long)]
    pub scan: bool,
}

pub fn run(c: BagCommand) -> Result<()> {
    match c {
        BagCommand::Info(a) => {
            let info = match tjy_graph::bag::info(&a.bag, a.scan) {
                Ok(i) => i,
                Err(e) => {
                    eprintln!("tjy bag info: {e}");
                    std::process::exit(1);
                }
            };
            if a.json {
                println!("{}", serde_json::to_string(&info)?);
            } else {
                println!("bag:         {}", info.path);
                println!("files:       {}", info.files.join(", "));
                println!("size:        {} bytes", info.bytes);
                println!("duration:    {:.3} s", info.duration_ns as f64 / 1e9);
                println!("messages:    {}", info.message_count);
                println!("compression: {}", info.compression);
                println!("read from:   {}", info.source);
                for t in &info.topics {
                    println!("  {:<40} {:<40} {:>8} msgs  {}", t.name, t.type_name, t.message_count, t.encoding);
                }
                if !info.damaged.is_empty() {
                    println!(
                        "damaged:     {} region(s), {} chunk(s) skipped, {} bytes unreadable{}",
                        info.damaged.regions.len(),
                        info.damaged.skipped_chunks,
                        info.damaged.unreadable_bytes,
                        if info.damaged.truncated { ", truncated" } else { "" }
                    );
                    for r in &info.damaged.regions {
                        println!("  {r}");
                    }
                }
            }
            Ok(())
        }
    }
}
