//! telearm firmware core (see README).
#![no_std]
