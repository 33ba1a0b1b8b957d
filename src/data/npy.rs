//! A reader for the `.npy` files of the authors' coords.
