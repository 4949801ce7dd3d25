//! `omav ctl`: one operator command to a running set (`omav up --operator`), over the
//! supervisor's iceoryx2 request-response service; prints the answer (accepted or refused and
//! why, the phase and the set's mode after it). Exit code 1 when refused.

use anyhow::{bail, Context, Result};
use omav_messages::{operator, OperatorReply, OperatorRequest};
use omav_runtime::{monotonic_ns, Ports};
use omav_supervisor::watch::OPERATOR_RPC_QOS;

/// How often the answer is looked for.
const POLL: std::time::Duration = std::time::Duration::from_millis(1);

pub fn ctl(command: &str, namespace: Option<&str>, timeout_s: f64, json: bool) -> Result<bool> {
    let Some(cmd) = operator::command_of(command) else {
        bail!("unknown command `{command}`: one of {}", operator::COMMAND_NAMES.join(", "));
    };
    let ns = crate::the_set(namespace)?;
    let p = Ports::new("omav-ctl", &ns)?;
    let client = p.rpc_client::<OperatorRequest, OperatorReply>(operator::SERVICE, &OPERATOR_RPC_QOS).with_context(|| format!("the operator's command service of set `{ns}`"))?;
    let pending = client.send_copy(OperatorRequest { command: cmd }).with_context(|| format!("sending `{command}`"))?;
    let deadline = monotonic_ns() + (timeout_s * 1e9) as u64;
    let reply = loop {
        if let Some(r) = pending.receive().context("receiving the answer")? {
            break *r.payload();
        }
        if monotonic_ns() > deadline {
            bail!("no answer from the supervisor of set `{ns}` within {timeout_s} s (is it running? `omav up --adopt {ns}` takes a set over)");
        }
        std::thread::sleep(POLL);
    };
    let accepted = reply.accepted == 1;
    let mode = omav_messages::mode::name(reply.mode);
    if json {
        let v = serde_json::json!({
            "namespace": ns,
            "command": command,
            "accepted": accepted,
            "phase": operator::phase_name(reply.phase),
            "mode": mode,
            "reason": reply.reason,
            "task_s": reply.task_s,
            "text": reply.text(),
        });
        println!("{v}");
    } else {
        println!("{} {command}: {} [phase {}, task {:.2} s, mode {mode}]", if accepted { "ok" } else { "REFUSED" }, reply.text(), operator::phase_name(reply.phase), reply.task_s);
    }
    Ok(accepted)
}
