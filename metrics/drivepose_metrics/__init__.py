"""Built-in metrics of drivepose, registered through the `drivepose.metrics` entry points."""
