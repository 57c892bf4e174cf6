"""Files and streams: the recording folder and the frame sources that read it (or a bag, or a
live camera), several sources matched in time, the output CSV and one frame's estimate as it
stores it, and the uArm's serial port. The formats are on the docs' file formats page
(``docs/formats.md``)."""
