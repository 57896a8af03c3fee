//! Reading the CSV inputs of `fuse` and `angles` with errors that name file, line and column.
