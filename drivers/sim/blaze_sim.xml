<?xml version="1.0" encoding="utf-8"?>
<!-- GenICam description of the simulated blaze-like ToF camera (cellctl drivers/sim/tof_camera.py).
     Served by Aravis.GvFakeCamera. Registers 0x100-0x13c and 0x300-0x30c are the ones the fake
     camera core itself reads (size, acquisition, frame period, trigger); 0x4000-0x40ff is the
     simulator's own block, kept up to date by tof_camera.py, which renders outside the
     fake camera's GVCP thread. One component per GVSP buffer:
     the enabled components of one rendered frame go out as consecutive buffers, in the order
     Range, Intensity, Confidence, each with its own pixel format in the leader. -->
<RegisterDescription
	ModelName="blaze-sim"
	VendorName="cellctl"
	StandardNameSpace="None"
	SchemaMajorVersion="1"
	SchemaMinorVersion="0"
	SchemaSubMinorVersion="1"
	MajorVersion="1"
	MinorVersion="0"
	SubMinorVersion="0"
	ToolTip="Simulated blaze-like time-of-flight camera"
	ProductGuid="0"
	VersionGuid="0"
	xmlns="http://www.genicam.org/GenApi/Version_1_0"
	xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance"
	xsi:schemaLocation="http://www.genicam.org/GenApi/Version_1_0 GenApiSchema.xsd">

	<Category Name="Root" NameSpace="Standard">
		<pFeature>DeviceControl</pFeature>
		<pFeature>ImageFormatControl</pFeature>
		<pFeature>AcquisitionControl</pFeature>
		<pFeature>Scan3dControl</pFeature>
		<pFeature>DepthControl</pFeature>
		<pFeature>TransportLayerControl</pFeature>
	</Category>

	<!-- ================================================================ device control -->
	<Category Name="DeviceControl" NameSpace="Standard">
		<pFeature>DeviceVendorName</pFeature>
		<pFeature>DeviceModelName</pFeature>
		<pFeature>DeviceManufacturerInfo</pFeature>
		<pFeature>DeviceVersion</pFeature>
		<pFeature>DeviceSerialNumber</pFeature>
		<pFeature>DeviceUserID</pFeature>
	</Category>

	<StringReg Name="DeviceVendorName" NameSpace="Standard">
		<Address>0x48</Address>
		<Length>32</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
	</StringReg>

	<StringReg Name="DeviceModelName" NameSpace="Standard">
		<Address>0x68</Address>
		<Length>32</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
	</StringReg>

	<StringReg Name="DeviceVersion" NameSpace="Standard">
		<Address>0x88</Address>
		<Length>32</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
	</StringReg>

	<StringReg Name="DeviceManufacturerInfo" NameSpace="Standard">
		<Address>0xa8</Address>
		<Length>48</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
	</StringReg>

	<StringReg Name="DeviceSerialNumber" NameSpace="Standard">
		<Address>0xd8</Address>
		<Length>16</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
	</StringReg>

	<StringReg Name="DeviceUserID" NameSpace="Standard">
		<Address>0xe8</Address>
		<Length>16</Length>
		<AccessMode>RW</AccessMode>
		<pPort>Device</pPort>
	</StringReg>

	<!-- ================================================================ image format -->
	<Category Name="ImageFormatControl" NameSpace="Standard">
		<pFeature>SensorWidth</pFeature>
		<pFeature>SensorHeight</pFeature>
		<pFeature>Width</pFeature>
		<pFeature>Height</pFeature>
		<pFeature>OffsetX</pFeature>
		<pFeature>OffsetY</pFeature>
		<pFeature>ComponentSelector</pFeature>
		<pFeature>ComponentEnable</pFeature>
		<pFeature>ComponentIDValue</pFeature>
		<pFeature>PixelFormat</pFeature>
	</Category>

	<IntReg Name="SensorWidth" NameSpace="Standard">
		<Address>0x11c</Address>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<IntReg Name="SensorHeight" NameSpace="Standard">
		<Address>0x118</Address>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<!-- the ToF sensor always reads out fully: Width/Height are fixed at the sensor size -->
	<IntReg Name="Width" NameSpace="Standard">
		<Address>0x100</Address>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<IntReg Name="Height" NameSpace="Standard">
		<Address>0x104</Address>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<IntReg Name="OffsetX" NameSpace="Standard">
		<Address>0x130</Address>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<IntReg Name="OffsetY" NameSpace="Standard">
		<Address>0x134</Address>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<Enumeration Name="ComponentSelector" NameSpace="Standard">
		<EnumEntry Name="Range" NameSpace="Standard">
			<Value>0</Value>
		</EnumEntry>
		<EnumEntry Name="Intensity" NameSpace="Standard">
			<Value>1</Value>
		</EnumEntry>
		<EnumEntry Name="Confidence" NameSpace="Standard">
			<Value>2</Value>
		</EnumEntry>
		<pValue>ComponentSelectorRegister</pValue>
	</Enumeration>

	<IntReg Name="ComponentSelectorRegister" NameSpace="Custom">
		<Address>0x4020</Address>
		<Length>4</Length>
		<AccessMode>RW</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<Boolean Name="ComponentEnable" NameSpace="Standard">
		<pValue>ComponentEnableRegister</pValue>
		<OnValue>1</OnValue>
		<OffValue>0</OffValue>
	</Boolean>

	<IntReg Name="ComponentEnableRegister" NameSpace="Custom">
		<Address>0x4000</Address>
		<pIndex Offset="4">ComponentSelectorRegister</pIndex>
		<Length>4</Length>
		<AccessMode>RW</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<IntReg Name="ComponentIDValue" NameSpace="Standard">
		<Address>0x4024</Address>
		<pIndex Offset="4">ComponentSelectorRegister</pIndex>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<!-- one pixel format per component: Range Coord3D_C16, Intensity Mono16, Confidence Confidence16 -->
	<Enumeration Name="PixelFormat" NameSpace="Standard">
		<EnumEntry Name="Coord3D_C16" NameSpace="Standard">
			<Value>17825976</Value>
		</EnumEntry>
		<EnumEntry Name="Mono16" NameSpace="Standard">
			<Value>17825799</Value>
		</EnumEntry>
		<EnumEntry Name="Confidence16" NameSpace="Standard">
			<Value>17825991</Value>
		</EnumEntry>
		<pValue>PixelFormatRegister</pValue>
	</Enumeration>

	<IntReg Name="PixelFormatRegister" NameSpace="Custom">
		<Address>0x4010</Address>
		<pIndex Offset="4">ComponentSelectorRegister</pIndex>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<!-- ================================================================ acquisition -->
	<Category Name="AcquisitionControl" NameSpace="Standard">
		<pFeature>AcquisitionMode</pFeature>
		<pFeature>AcquisitionStart</pFeature>
		<pFeature>AcquisitionStop</pFeature>
		<pFeature>AcquisitionFrameRate</pFeature>
		<pFeature>ExposureTime</pFeature>
		<pFeature>TriggerSelector</pFeature>
		<pFeature>TriggerMode</pFeature>
		<pFeature>TriggerSource</pFeature>
		<pFeature>TriggerSoftware</pFeature>
	</Category>

	<Command Name="AcquisitionStart" NameSpace="Standard">
		<pValue>AcquisitionCommandRegister</pValue>
		<CommandValue>1</CommandValue>
	</Command>

	<Command Name="AcquisitionStop" NameSpace="Standard">
		<pValue>AcquisitionCommandRegister</pValue>
		<CommandValue>0</CommandValue>
	</Command>

	<!-- the simulator starts the fake camera core's stream (register 0x124) or its own multipart stream -->
	<IntReg Name="AcquisitionCommandRegister" NameSpace="Custom">
		<Address>0x4094</Address>
		<Length>4</Length>
		<AccessMode>WO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<Enumeration Name="AcquisitionMode" NameSpace="Standard">
		<EnumEntry Name="Continuous" NameSpace="Standard">
			<Value>1</Value>
		</EnumEntry>
		<EnumEntry Name="SingleFrame" NameSpace="Standard">
			<Value>2</Value>
		</EnumEntry>
		<EnumEntry Name="MultiFrame" NameSpace="Standard">
			<Value>3</Value>
		</EnumEntry>
		<pValue>AcquisitionModeRegister</pValue>
	</Enumeration>

	<IntReg Name="AcquisitionModeRegister" NameSpace="Custom">
		<Address>0x12c</Address>
		<Length>4</Length>
		<AccessMode>RW</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<!-- frames (all enabled components) per second; the simulator sets the buffer period -->
	<Float Name="AcquisitionFrameRate" NameSpace="Standard">
		<pValue>AcquisitionFrameRateRegister</pValue>
		<Min>1.0</Min>
		<Max>30.0</Max>
		<Unit>Hz</Unit>
	</Float>

	<FloatReg Name="AcquisitionFrameRateRegister" NameSpace="Custom">
		<Address>0x4040</Address>
		<Length>8</Length>
		<AccessMode>RW</AccessMode>
		<pPort>Device</pPort>
		<Endianess>BigEndian</Endianess>
	</FloatReg>

	<Float Name="ExposureTime" NameSpace="Standard">
		<pValue>ExposureTimeRegister</pValue>
		<Min>100.0</Min>
		<Max>1000.0</Max>
		<Unit>us</Unit>
	</Float>

	<FloatReg Name="ExposureTimeRegister" NameSpace="Custom">
		<Address>0x4048</Address>
		<Length>8</Length>
		<AccessMode>RW</AccessMode>
		<pPort>Device</pPort>
		<Endianess>BigEndian</Endianess>
	</FloatReg>

	<Enumeration Name="TriggerSelector" NameSpace="Standard">
		<EnumEntry Name="FrameStart" NameSpace="Standard">
			<Value>0</Value>
		</EnumEntry>
		<pValue>TriggerSelectorInteger</pValue>
	</Enumeration>

	<Integer Name="TriggerSelectorInteger" NameSpace="Custom">
		<Value>0</Value>
	</Integer>

	<Enumeration Name="TriggerMode" NameSpace="Standard">
		<EnumEntry Name="Off" NameSpace="Standard">
			<Value>0</Value>
		</EnumEntry>
		<EnumEntry Name="On" NameSpace="Standard">
			<Value>1</Value>
		</EnumEntry>
		<pValue>TriggerModeRegister</pValue>
	</Enumeration>

	<IntReg Name="TriggerModeRegister" NameSpace="Custom">
		<Address>0x300</Address>
		<Length>4</Length>
		<AccessMode>RW</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<Enumeration Name="TriggerSource" NameSpace="Standard">
		<EnumEntry Name="Line0" NameSpace="Standard">
			<Value>0</Value>
		</EnumEntry>
		<EnumEntry Name="Software" NameSpace="Standard">
			<Value>1</Value>
		</EnumEntry>
		<pValue>TriggerSourceRegister</pValue>
	</Enumeration>

	<IntReg Name="TriggerSourceRegister" NameSpace="Custom">
		<Address>0x304</Address>
		<Length>4</Length>
		<AccessMode>RW</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<Command Name="TriggerSoftware" NameSpace="Standard">
		<pValue>TriggerSoftwareCommandRegister</pValue>
		<CommandValue>1</CommandValue>
	</Command>

	<!-- the simulator renders the frame, then releases it through the core's trigger register 0x30c -->
	<IntReg Name="TriggerSoftwareCommandRegister" NameSpace="Custom">
		<Address>0x4090</Address>
		<Length>4</Length>
		<AccessMode>WO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<!-- ================================================================ 3D -->
	<Category Name="Scan3dControl" NameSpace="Standard">
		<pFeature>Scan3dDistanceUnit</pFeature>
		<pFeature>Scan3dCoordinateSystem</pFeature>
		<pFeature>Scan3dCoordinateSelector</pFeature>
		<pFeature>Scan3dCoordinateScale</pFeature>
		<pFeature>Scan3dCoordinateOffset</pFeature>
		<pFeature>Scan3dInvalidDataFlag</pFeature>
		<pFeature>Scan3dInvalidDataValue</pFeature>
		<pFeature>Scan3dFocalLength</pFeature>
		<pFeature>Scan3dPrincipalPointU</pFeature>
		<pFeature>Scan3dPrincipalPointV</pFeature>
	</Category>

	<Enumeration Name="Scan3dDistanceUnit" NameSpace="Standard">
		<EnumEntry Name="Millimeter" NameSpace="Standard">
			<Value>0</Value>
		</EnumEntry>
		<Value>0</Value>
	</Enumeration>

	<Enumeration Name="Scan3dCoordinateSystem" NameSpace="Standard">
		<EnumEntry Name="Cartesian" NameSpace="Standard">
			<Value>0</Value>
		</EnumEntry>
		<Value>0</Value>
	</Enumeration>

	<Enumeration Name="Scan3dCoordinateSelector" NameSpace="Standard">
		<EnumEntry Name="CoordinateC" NameSpace="Standard">
			<Value>2</Value>
		</EnumEntry>
		<Value>2</Value>
	</Enumeration>

	<!-- millimetres per C16 unit: depends on the operating mode (range / resolution trade-off) -->
	<SwissKnife Name="Scan3dCoordinateScale" NameSpace="Standard">
		<pVariable Name="MODE">OperatingModeRegister</pVariable>
		<Formula>(MODE = 0) ? 0.125 : 0.25</Formula>
		<Unit>mm</Unit>
	</SwissKnife>

	<FloatReg Name="Scan3dCoordinateOffset" NameSpace="Standard">
		<Address>0x4058</Address>
		<Length>8</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Endianess>BigEndian</Endianess>
	</FloatReg>

	<Boolean Name="Scan3dInvalidDataFlag" NameSpace="Standard">
		<pValue>Scan3dInvalidDataFlagRegister</pValue>
		<OnValue>1</OnValue>
		<OffValue>0</OffValue>
	</Boolean>

	<IntReg Name="Scan3dInvalidDataFlagRegister" NameSpace="Custom">
		<Address>0x4080</Address>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<FloatReg Name="Scan3dInvalidDataValue" NameSpace="Standard">
		<Address>0x4060</Address>
		<Length>8</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Endianess>BigEndian</Endianess>
	</FloatReg>

	<!-- pinhole intrinsics in pixels -->
	<FloatReg Name="Scan3dFocalLength" NameSpace="Standard">
		<Address>0x4068</Address>
		<Length>8</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Endianess>BigEndian</Endianess>
	</FloatReg>

	<FloatReg Name="Scan3dPrincipalPointU" NameSpace="Standard">
		<Address>0x4070</Address>
		<Length>8</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Endianess>BigEndian</Endianess>
	</FloatReg>

	<FloatReg Name="Scan3dPrincipalPointV" NameSpace="Standard">
		<Address>0x4078</Address>
		<Length>8</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Endianess>BigEndian</Endianess>
	</FloatReg>

	<!-- ================================================================ ToF depth processing -->
	<Category Name="DepthControl" NameSpace="Custom">
		<pFeature>OperatingMode</pFeature>
		<pFeature>ConfidenceThreshold</pFeature>
		<pFeature>DepthMin</pFeature>
		<pFeature>DepthMax</pFeature>
	</Category>

	<Enumeration Name="OperatingMode" NameSpace="Custom">
		<EnumEntry Name="ShortRange" NameSpace="Custom">
			<Value>0</Value>
		</EnumEntry>
		<EnumEntry Name="LongRange" NameSpace="Custom">
			<Value>1</Value>
		</EnumEntry>
		<pValue>OperatingModeRegister</pValue>
	</Enumeration>

	<IntReg Name="OperatingModeRegister" NameSpace="Custom">
		<Address>0x4030</Address>
		<Length>4</Length>
		<AccessMode>RW</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<!-- pixels whose confidence is below the threshold are sent as Scan3dInvalidDataValue -->
	<Integer Name="ConfidenceThreshold" NameSpace="Custom">
		<pValue>ConfidenceThresholdRegister</pValue>
		<Min>0</Min>
		<Max>65535</Max>
	</Integer>

	<IntReg Name="ConfidenceThresholdRegister" NameSpace="Custom">
		<Address>0x4034</Address>
		<Length>4</Length>
		<AccessMode>RW</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<!-- depth window in millimetres; range outside it is invalid -->
	<Integer Name="DepthMin" NameSpace="Custom">
		<pValue>DepthMinRegister</pValue>
		<Min>0</Min>
		<Max>10000</Max>
		<Unit>mm</Unit>
	</Integer>

	<IntReg Name="DepthMinRegister" NameSpace="Custom">
		<Address>0x4038</Address>
		<Length>4</Length>
		<AccessMode>RW</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<Integer Name="DepthMax" NameSpace="Custom">
		<pValue>DepthMaxRegister</pValue>
		<Min>1</Min>
		<Max>10000</Max>
		<Unit>mm</Unit>
	</Integer>

	<IntReg Name="DepthMaxRegister" NameSpace="Custom">
		<Address>0x403c</Address>
		<Length>4</Length>
		<AccessMode>RW</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<!-- ================================================================ transport layer -->
	<Category Name="TransportLayerControl" NameSpace="Standard">
		<pFeature>PayloadSize</pFeature>
		<pFeature>GevSCPSPacketSize</pFeature>
		<pFeature>GevTimestampTickFrequency</pFeature>
		<pFeature>GevSCCFGMultiPartEnable</pFeature>
	</Category>

	<IntSwissKnife Name="PayloadSize" NameSpace="Standard">
		<pVariable Name="WIDTH">Width</pVariable>
		<pVariable Name="HEIGHT">Height</pVariable>
		<pVariable Name="PIXELFORMAT">PixelFormat</pVariable>
		<Formula>WIDTH * HEIGHT * ((PIXELFORMAT>>16)&amp;0xFF) / 8</Formula>
	</IntSwissKnife>

	<Integer Name="GevSCPSPacketSize" NameSpace="Standard">
		<pValue>GevSCPSPacketSizeRegister</pValue>
		<Min>576</Min>
		<Max>9000</Max>
		<Inc>4</Inc>
	</Integer>

	<MaskedIntReg Name="GevSCPSPacketSizeRegister" NameSpace="Custom">
		<Address>0xd04</Address>
		<Length>4</Length>
		<AccessMode>RW</AccessMode>
		<pPort>Device</pPort>
		<LSB>31</LSB>
		<MSB>16</MSB>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</MaskedIntReg>

	<IntReg Name="GevTimestampTickFrequency" NameSpace="Standard">
		<Address>0x940</Address>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<!-- on: the enabled components of a frame travel as the parts of one multipart block (GVSP 2.x,
	     extended ids); off: one component per block -->
	<Boolean Name="GevSCCFGMultiPartEnable" NameSpace="Standard">
		<pValue>MultiPartEnableRegister</pValue>
		<OnValue>1</OnValue>
		<OffValue>0</OffValue>
	</Boolean>

	<IntReg Name="MultiPartEnableRegister" NameSpace="Custom">
		<Address>0x4098</Address>
		<Length>4</Length>
		<AccessMode>RW</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<Integer Name="TLParamsLocked">
		<Visibility>Invisible</Visibility>
		<Value>0</Value>
		<Min>0</Min>
		<Max>1</Max>
	</Integer>

	<Port Name="Device" NameSpace="Standard">
	</Port>

</RegisterDescription>
