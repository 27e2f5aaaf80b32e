//! Hungarian matching and the D3G losses (filled by the loss work).
