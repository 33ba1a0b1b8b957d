//! Export of labels (COCO).
