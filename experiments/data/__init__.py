"""Data making: the expert training set (`make_data`), the held-out test sets (`make_testsets`) and validation sets (`make_valsets`)."""
