"""Built-in dataset adapters of drivepose, registered through the `drivepose.adapters` entry points."""
