"""Built-in pose optimizers of drivepose, registered through the `drivepose.optimizers` entry points."""
