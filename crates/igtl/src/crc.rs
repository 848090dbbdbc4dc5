//! CRC-64 as OpenIGTLink computes it (`igtl_util.c`): the ECMA-182 polynomial
//! `0x42F0E1EBA9EA3693`, MSB first, initial value 0, no reflection, no final XOR.

/// The ECMA-182 polynomial.
pub const POLY: u64 = 0x42F0_E1EB_A9EA_3693;

const fn table() -> [u64; 256] {
    let mut t = [0u64; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = (i as u64) << 56;
        let mut k = 0;
        while k < 8 {
            c = if c & (1 << 63) != 0 {
                (c << 1) ^ POLY
            } else {
                c << 1
            };
            k += 1;
        }
        t[i] = c;
        i += 1;
    }
    t
}

static TABLE: [u64; 256] = table();

/// The CRC-64 of `data`, continuing from `crc` (0 for a new message).
pub fn update(mut crc: u64, data: &[u8]) -> u64 {
    for &b in data {
        crc = TABLE[((crc >> 56) as u8 ^ b) as usize] ^ (crc << 8);
    }
    crc
}

/// The CRC-64 of `data`.
pub fn crc64(data: &[u8]) -> u64 {
    update(0, data)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_table_is_the_one_of_the_reference_implementation() {
        // First entries of the table in OpenIGTLink's igtl_util.c.
        assert_eq!(TABLE[1], 0x42F0_E1EB_A9EA_3693);
        assert_eq!(TABLE[2], 0x85E1_C3D7_53D4_6D26);
        assert_eq!(TABLE[255], 0x9AFC_E626_CE85_B507);
    }

    #[test]
    fn check_value_of_crc64_ecma182() {
        // The catalogue check value of CRC-64/ECMA-182 (init 0, no reflection, no xorout).
        assert_eq!(crc64(b"123456789"), 0x6C40_DF5F_0B49_7347);
        assert_eq!(crc64(b""), 0);
        let (a, b) = b"123456789".split_at(4);
        assert_eq!(update(crc64(a), b), crc64(b"123456789"));
    }
}
