//! Real-time scheduling where the OS allows it: `VISDYN_RT_PRIORITY=N`
//! (1..=99) puts the node's threads under `SCHED_FIFO` at priority N, so a
//! CPU hog at normal priority cannot delay a frame. Without the right
//! (`CAP_SYS_NICE` or an `rtprio` limit) the node says so and runs as before.

/// The environment variable that asks for `SCHED_FIFO` and its priority.
pub const RT_PRIORITY_ENV: &str = "VISDYN_RT_PRIORITY";

/// Applies [`RT_PRIORITY_ENV`] to the calling thread (threads it starts
/// later inherit the policy). Returns the priority when it took effect.
pub fn realtime_from_env() -> Option<i32> {
    let value = std::env::var(RT_PRIORITY_ENV).ok()?;
    let priority = match value.trim().parse::<i32>() {
        Ok(p) if (1..=99).contains(&p) => p,
        _ => {
            tracing::warn!("{RT_PRIORITY_ENV}={value:?}: expected 1..=99; normal scheduling");
            return None;
        }
    };
    match set_fifo(priority) {
        Ok(()) => {
            tracing::info!(priority, "SCHED_FIFO");
            Some(priority)
        }
        Err(e) => {
            tracing::warn!(
                "{RT_PRIORITY_ENV}={priority}: the OS refused SCHED_FIFO ({e}; needs \
                 CAP_SYS_NICE or an rtprio limit); normal scheduling"
            );
            None
        }
    }
}

fn set_fifo(priority: i32) -> std::io::Result<()> {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: a plain syscall on this thread with a valid sched_param.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bad_priority_is_refused_without_touching_the_scheduler() {
        // not set: nothing happens
        std::env::remove_var(RT_PRIORITY_ENV);
        assert_eq!(realtime_from_env(), None);
        std::env::set_var(RT_PRIORITY_ENV, "150");
        assert_eq!(realtime_from_env(), None);
        std::env::set_var(RT_PRIORITY_ENV, "fast");
        assert_eq!(realtime_from_env(), None);
        std::env::remove_var(RT_PRIORITY_ENV);
        assert_eq!(unsafe { libc::sched_getscheduler(0) }, libc::SCHED_OTHER);
    }
}
