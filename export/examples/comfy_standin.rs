//! Local ComfyUI stand-ins (the tests' server, ComfyUI's HTTP and WebSocket API)
//! for `neft comfy bench`: `comfy_standin [SERVERS] [WORK_MS]` starts SERVERS
//! (default 3, at most 16) servers that each take WORK_MS (default 100) per
//! prompt, one prompt at a time like one GPU, prints one URL per line, and serves
//! until its standard input closes.

#[path = "../tests/support/comfy_standin.rs"]
mod standin;

use std::io::{Read, Write};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let number = |i: usize, default: u64, max: u64, what: &str| -> u64 {
        match args.get(i) {
            None => default,
            Some(a) => match a.parse::<u64>() {
                Ok(v) if (1..=max).contains(&v) => v,
                _ => {
                    eprintln!(
                        "comfy_standin: {what} {a:?}: expected a whole number from 1 to {max}"
                    );
                    std::process::exit(2);
                }
            },
        }
    };
    let n = number(0, 3, 16, "SERVERS");
    let work_ms = number(1, 100, 60_000, "WORK_MS");
    let servers: Vec<standin::StandIn> = (0..n)
        .map(|_| {
            let s = standin::StandIn::start(standin::Mode::Http);
            {
                let mut st = s.state.lock().unwrap();
                st.work_ms = work_ms;
                st.first_poll_empty = false;
            }
            s
        })
        .collect();
    let mut out = std::io::stdout();
    for s in &servers {
        let _ = writeln!(out, "{}", s.url);
    }
    let _ = out.flush();
    let _ = std::io::stdin().read_to_end(&mut Vec::new());
}
