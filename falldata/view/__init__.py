"""Stage "view": an episode in Rerun (`viewer`), and the dataset's HTML report (`report`)."""
