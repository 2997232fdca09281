//! Firmware of O3N for a simulated Cortex-M; filled by the firmware issue.
#![no_std]
