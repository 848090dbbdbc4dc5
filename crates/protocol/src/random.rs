//! The one source of random bytes for nonces, challenges and keys (feature `std`): the
//! operating system's CSPRNG through `getrandom`. It fails closed: an error, never
//! zeros or clock-derived bytes.

/// The operating system's random source failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RandomError(pub getrandom::Error);

impl core::fmt::Display for RandomError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "the operating system's random source failed: {}", self.0)
    }
}

impl std::error::Error for RandomError {}

/// Fills `buf` with random bytes from the OS CSPRNG.
pub fn fill(buf: &mut [u8]) -> Result<(), RandomError> {
    getrandom::fill(buf).map_err(RandomError)
}

/// `N` random bytes from the OS CSPRNG.
pub fn bytes<const N: usize>() -> Result<[u8; N], RandomError> {
    let mut b = [0u8; N];
    fill(&mut b)?;
    Ok(b)
}

#[cfg(test)]
mod tests {
    #[test]
    fn draws_differ() {
        let a = super::bytes::<32>().expect("random");
        let b = super::bytes::<32>().expect("random");
        assert_ne!(a, b);
        assert_ne!(a, [0; 32]);
    }
}
