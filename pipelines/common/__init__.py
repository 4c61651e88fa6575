"""Infrastructure shared by every stage: errors, atomic files, stage records, console."""
