//! The command lease: at most one session holds it and may move the robot; taking and
//! releasing it resets the step limit's reference.

use super::ServerShared;

pub(super) struct Lease {
    pub(super) id: u64,
}

impl ServerShared {
    pub(super) fn take_lease(&self, id: u64) -> bool {
        let mut l = self.lease.lock().unwrap_or_else(|p| p.into_inner());
        if l.is_none() {
            *l = Some(Lease { id });
            drop(l);
            self.reset_step_reference();
            let mut g = self.commands();
            let c = &mut *g;
            c.snap.lease_active = true;
            c.snap.alive = c.snap.alive.wrapping_add(1);
            c.writer.publish(&c.snap);
            true
        } else {
            false
        }
    }

    pub(super) fn release_lease(&self, id: u64) -> bool {
        let mut l = self.lease.lock().unwrap_or_else(|p| p.into_inner());
        if l.as_ref().map(|l| l.id) == Some(id) {
            *l = None;
            drop(l);
            self.reset_step_reference();
            let mut g = self.commands();
            let c = &mut *g;
            c.snap.lease_active = false;
            c.writer.publish(&c.snap);
            true
        } else {
            false
        }
    }
}
