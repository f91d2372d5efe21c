"""After a run: its recording, the plant's truth and the summary as arrays; the paper's figures and metrics."""
